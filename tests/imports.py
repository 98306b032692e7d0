"""What importing some modules pulls in, asked of a fresh interpreter (the test process
itself has imported everything by the time a test runs)."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from collections.abc import Sequence
from types import ModuleType


def modules_of(package: ModuleType, skip: Sequence[str] = ()) -> list[str]:
    """The full names of a package's modules (one level), less those named in ``skip``."""
    return [
        f"{package.__name__}.{m.name}"
        for m in pkgutil.iter_modules(package.__path__)
        if m.name not in skip
    ]


def loaded_by(modules: Sequence[str], forbidden: Sequence[str]) -> list[str]:
    """The modules of ``forbidden`` (each a module or package name, its submodules included)
    that a fresh interpreter holds after importing ``modules``, sorted."""
    code = (
        "import importlib, sys\n"
        f"for m in {list(modules)!r}: importlib.import_module(m)\n"
        f"bad = {tuple(forbidden)!r}\n"
        "print(' '.join(sorted(k for k in sys.modules"
        " if any(k == b or k.startswith(b + '.') for b in bad))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"importing {modules} failed:\n{out.stderr}"
    return out.stdout.split()
