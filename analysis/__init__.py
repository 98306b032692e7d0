"""Analyses of trained models and their evaluations, run again as a model or a dataset
changes (each module's docstring gives its command, ``python -m civil.analysis.NAME``):

- ``success_map``: success against the target's distance from the seen regions, from
  ``civil-eval --json`` results;
- ``outcomes``: where a light or stack policy went down and which object it chose;
- ``distractor``: where a pick policy closed the gripper, and whether it followed the
  distractor;
- ``feature_error``: how well a checkpoint's encoders locate the marked objects, per kind
  of recorded frame.

They may import the runtime, the simulator, the trainer and the dataset package; nothing
imports them.
"""
