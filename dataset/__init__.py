"""The dataset: its on-disk format (HDF5, torch-free), its checker and ``civil-data``, and the
annotation a real recording needs too (language grounding, masks and boxes, ArUco markers).

The collector writes it and the trainer reads it. Nothing here imports torch, pybullet or
zenoh; the grounding model (sentence-transformers, which pulls torch) loads only when a
``Grounder`` is built. This file imports nothing, so each module pulls only what it needs.
"""
