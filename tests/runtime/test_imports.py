"""The runtime is what runs on the robot computer: it must not pull in torch or pybullet."""

from __future__ import annotations

import civil.runtime
from tests.imports import loaded_by, modules_of

# h5py and the dataset package are the collector's and the trainer's, not the robot's.
FORBIDDEN = (
    "torch",
    "pybullet",
    "h5py",
    "civil.trainer",
    "civil.sim_robot",
    "civil.export",
    "civil.dataset",
)


def test_importing_every_runtime_module_loads_neither_torch_nor_pybullet() -> None:
    modules = modules_of(civil.runtime)
    assert "civil.runtime.protocol" in modules and "civil.runtime.transport" in modules
    bad = loaded_by(modules, FORBIDDEN)
    assert bad == [], f"runtime imported: {bad}"
