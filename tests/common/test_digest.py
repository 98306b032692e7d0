"""civil.common is imported by the runtime and the trainer alike: standard library only."""

from __future__ import annotations

import hashlib
from pathlib import Path

import civil.common
from civil.common.digest import sha256_file
from tests.imports import loaded_by, modules_of


def test_sha256_file_matches_hashlib_across_read_blocks(tmp_path: Path) -> None:
    path = tmp_path / "f.bin"
    data = bytes(range(256)) * (5 * 4096 + 3)  # a little over 5 MiB: several 1 MiB reads
    path.write_bytes(data)
    assert sha256_file(path) == hashlib.sha256(data).hexdigest()
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert sha256_file(empty) == hashlib.sha256(b"").hexdigest()


def test_common_imports_only_the_standard_library() -> None:
    modules = modules_of(civil.common)
    assert "civil.common.digest" in modules
    heavy = ("numpy", "h5py", "cv2", "torch", "civil.runtime", "civil.dataset", "civil.trainer")
    assert loaded_by(modules, heavy) == []
