"""The bench scripts are files, not a package: each test module loads the ones it tests."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]


def load_bench(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _torch_threads() -> Iterator[None]:
    """Several bench scripts pin torch to one thread, for the whole process, as a program
    may; run in-process here they would leave every later test on one core."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def reproduce() -> ModuleType:
    return load_bench("reproduce")


@pytest.fixture(scope="module")
def bench_train() -> ModuleType:
    return load_bench("bench_train")
