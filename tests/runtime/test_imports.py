"""The runtime is what runs on the robot computer: it must not pull in torch or pybullet."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import civil.runtime

FORBIDDEN = ("torch", "pybullet", "civil.trainer", "civil.sim_robot", "civil.export")


def test_importing_every_runtime_module_loads_neither_torch_nor_pybullet() -> None:
    modules = [f"civil.runtime.{m.name}" for m in pkgutil.iter_modules(civil.runtime.__path__)]
    assert "civil.runtime.protocol" in modules and "civil.runtime.transport" in modules
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"bad = sorted(k for k in sys.modules if k.startswith({FORBIDDEN!r}))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"runtime imported: {out.stdout.strip()}"
