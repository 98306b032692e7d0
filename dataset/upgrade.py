"""``civil-data upgrade``: give a file written before them the fields robomimic's loaders
read (``env_args``, per-demonstration ``rewards`` and ``dones``, ``/mask``), as a new
collection writes them (civil.dataset.format).

Nothing else in the file changes: the upgrade copies it, adds what is missing to the copy
and puts the copy in its place (``os.replace``), under the dataset's writer lock
(``<file>.writer.lock``, ``DatasetLock``), so that a collector appending to it at the same
time is refused, and a reader sees the old file or the new one, never half of either.
Masks that do not split the demonstrations into train and valid (a file appended to by
hand) are rewritten; ones that do are kept. A file that has everything is not touched.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import h5py

from civil.dataset.format import (
    Dataset,
    DatasetError,
    DatasetLock,
    DatasetMeta,
    env_args,
    fsync_dir,
    mask_problems,
    write_masks,
    write_rewards_and_dones,
)


@dataclass
class UpgradeReport:
    env_args: bool = False  # written
    rewards_and_dones: list[str] = field(default_factory=list)  # demonstrations given them
    masks: dict[str, int] | None = None  # names per mask, where written

    @property
    def changed(self) -> bool:
        return self.env_args or bool(self.rewards_and_dones) or self.masks is not None

    def describe(self) -> str:
        if not self.changed:
            return "already has what robomimic's loaders read; unchanged"
        parts = []
        if self.env_args:
            parts.append("env_args")
        if self.rewards_and_dones:
            parts.append(f"rewards and dones to {len(self.rewards_and_dones)} demonstrations")
        if self.masks is not None:
            parts.append(", ".join(f"mask/{k} ({n})" for k, n in self.masks.items()))
        return "added " + "; ".join(parts)


def upgrade(path: Path) -> UpgradeReport:
    """Add what robomimic's loaders read to a finished dataset, atomically, under its lock.

    Refused (``DatasetError``): a file that is not a dataset, the index of a collection
    that has not finished (``civil-collect --append`` finishes it, and writes the fields),
    a symbolic link, a file another writer holds (``DatasetBusy``)."""
    path = Path(path)
    if path.is_symlink():
        raise DatasetError(f"{path} is a symbolic link: upgrade {path.resolve()} itself")
    with DatasetLock(path):
        with Dataset(path) as ds:
            names = ds.names()
        with h5py.File(path, "r") as f:
            if f.attrs.get("civil_index", False):
                raise DatasetError(
                    f"{path} is the index of an unfinished collection: "
                    "civil-collect --append finishes it and writes these fields"
                )
            report = _plan(f, path, names)
        if not report.changed:
            return report
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            shutil.copy2(path, tmp)  # the same bytes, mode and times
            with h5py.File(tmp, "r+") as f:
                _apply(f, report, names)
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fsync_dir(path.parent)
        return report


def _plan(f: h5py.File, path: Path, names: list[str]) -> UpgradeReport:
    report = UpgradeReport()
    report.env_args = "env_args" not in f["data"].attrs
    for name in names:
        g = f[f"data/{name}"]
        if "actions" in g and ("rewards" not in g or "dones" not in g):
            report.rewards_and_dones.append(name)
    if mask_problems(f, path, names):
        report.masks = {}  # filled in when written
    return report


def _apply(f: h5py.File, report: UpgradeReport, names: list[str]) -> None:
    if report.env_args:
        meta = DatasetMeta.from_attrs(f["data"].attrs, f.filename)
        f["data"].attrs["env_args"] = json.dumps(env_args(meta))
    for name in report.rewards_and_dones:
        g = f[f"data/{name}"]
        for key in ("rewards", "dones"):
            if key in g:
                del g[key]  # one without the other: both anew
        write_rewards_and_dones(g, int(g.attrs["num_samples"]), bool(g.attrs.get("success")))
    if report.masks is not None:
        write_masks(f, names)
        report.masks = {k: int(f["mask"][k].shape[0]) for k in f["mask"]}
