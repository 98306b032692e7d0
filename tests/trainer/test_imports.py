"""The trainer reads datasets through civil.dataset only: it must load neither the
simulator, the runtime, the exporter, zenoh, pybullet nor onnxruntime."""

from __future__ import annotations

import civil.trainer
from tests.imports import loaded_by, modules_of

FORBIDDEN = (
    "civil.sim_robot",
    "civil.runtime",
    "civil.export",
    "zenoh",
    "pybullet",
    "onnxruntime",
)


def test_importing_train_loads_neither_the_simulator_nor_the_runtime() -> None:
    bad = loaded_by(["civil.trainer.train"], FORBIDDEN)
    assert bad == [], f"civil.trainer.train imported: {bad}"


def test_importing_every_trainer_module_loads_neither_the_simulator_nor_the_runtime() -> None:
    modules = modules_of(civil.trainer, skip=("__main__",))  # __main__ runs the command
    assert {"civil.trainer.train", "civil.trainer.data", "civil.trainer.cli"} <= set(modules)
    bad = loaded_by(modules, FORBIDDEN)
    assert bad == [], f"civil.trainer imported: {bad}"
