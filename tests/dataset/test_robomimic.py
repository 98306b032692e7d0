"""Datasets robomimic's own loaders read: ``env_args``, per-demonstration ``rewards`` and
``dones``, the ``mask/train`` and ``mask/valid`` filter keys, written by new collections
and added to an old file by ``civil-data upgrade``.

robomimic is a test dependency installed without its dependencies (``.ci/run``): its
``robomimic.utils.dataset`` imports with torch, h5py and numpy alone;
``robomimic.utils.file_utils`` imports robomimic's algorithms and models too, and those
torchvision, whose only Linux wheels on PyPI are CUDA builds that do not load against the
CPU torch. Where torchvision cannot be imported, ``file_utils`` is imported with
``robomimic.algo`` (the algorithms, which file_utils only names for loading checkpoints)
left out of it, so that its dataset readers run as they are.
"""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pytest

from civil.dataset.cli import main as civil_data
from civil.dataset.format import (
    ROBOMIMIC_ENV_TYPE,
    SIMULATOR,
    Dataset,
    DatasetLock,
    DatasetWriter,
    check,
    info,
    split_demos,
)
from civil.dataset.upgrade import upgrade
from tests.dataset.test_format import episode, meta

try:
    import robomimic.utils.dataset as rm_dataset
    import robomimic.utils.obs_utils as rm_obs

    ROBOMIMIC = None
except ImportError as exc:  # pragma: no cover - the reason is the skip's
    ROBOMIMIC = f"robomimic cannot be imported ({exc}); .ci/run installs it"

needs_robomimic = pytest.mark.skipif(ROBOMIMIC is not None, reason=ROBOMIMIC or "")


@pytest.fixture
def file_utils(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    """robomimic.utils.file_utils, imported for real; without robomimic.algo where
    torchvision is missing (the module docstring says why)."""
    monkeypatch.delitem(sys.modules, "robomimic.utils.file_utils", raising=False)
    try:
        import torchvision  # noqa: F401
    except (ImportError, RuntimeError):
        algo = types.ModuleType("robomimic.algo")
        algo.algo_factory = algo.RolloutPolicy = None
        monkeypatch.setitem(sys.modules, "robomimic.algo", algo)
    import robomimic.utils.file_utils as fu

    yield fu
    sys.modules.pop("robomimic.utils.file_utils", None)  # not kept beside a stand-in


def written(tmp_path: Path, demos: int = 5, play: int = 2) -> Path:
    out = tmp_path / "d.hdf5"
    writer = DatasetWriter(out, meta())
    for i in range(demos):
        writer.add(episode(3 + i, i))
    for i in range(play):
        writer.add(episode(4, 100 + i, play=True), play=True)
    writer.consolidate()
    return out


def old_file(src: Path, dst: Path) -> Path:
    """A copy of ``src`` as the collector wrote it before robomimic's fields."""
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        del f["data"].attrs["env_args"]
        del f["mask"]
        for name in f["data"]:
            del f[f"data/{name}/rewards"], f[f"data/{name}/dones"]
    return dst


def contents(path: Path) -> dict[str, object]:
    """Every dataset's bytes, shape and dtype and every attribute, by HDF5 path."""
    out: dict[str, object] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj: h5py.HLObject) -> None:
            for k, v in obj.attrs.items():
                out[f"{name}@{k}"] = np.asarray(v).tobytes()
            if isinstance(obj, h5py.Dataset):
                out[name] = (obj.shape, str(obj.dtype), obj[()].tobytes())

        visit("/", f)
        f.visititems(visit)
    return out


# ---------------------------------------------------------------- without robomimic


def test_the_split_is_the_trainers_with_its_defaults() -> None:
    from civil.trainer.config import TrainConfig
    from civil.trainer.data import split_episodes

    defaults = TrainConfig.__dataclass_fields__
    for n in range(0, 45):
        want = split_episodes(n, defaults["val_fraction"].default, defaults["seed"].default)
        assert split_demos(n) == want, n


def test_a_new_file_has_env_args_rewards_dones_and_masks_of_demonstrations(
    tmp_path: Path,
) -> None:
    out = tmp_path / "d.hdf5"
    writer = DatasetWriter(out, meta())
    for i in range(5):
        ep = episode(3 + i, i)
        ep.attrs["success"] = i != 2  # one that failed: no reward
        writer.add(ep)
    writer.add(episode(4, 100, play=True), play=True)
    with h5py.File(out) as f:  # the index of a collection in progress has them too
        assert len(f["mask/train"]) + len(f["mask/valid"]) == 5
    writer.consolidate()
    with h5py.File(out) as f:
        env = json.loads(f["data"].attrs["env_args"])
        assert env == {
            "env_name": SIMULATOR,
            "type": ROBOMIMIC_ENV_TYPE,
            "env_kwargs": {"task": "pick", "control_hz": 10.0},
        }
        for i in range(5):
            g = f[f"data/demo_{i}"]
            t = 3 + i
            assert g["rewards"].shape == (t,) and g["rewards"].dtype == np.float32
            assert g["dones"].shape == (t,) and g["dones"].dtype == np.uint8
            assert g["rewards"][()].tolist() == [0.0] * (t - 1) + [float(i != 2)]
            assert g["dones"][()].tolist() == [0] * (t - 1) + [1]
        assert "rewards" not in f["play/play_0"] and "dones" not in f["play/play_0"]
        train = [n.decode() for n in f["mask/train"][()]]
        valid = [n.decode() for n in f["mask/valid"][()]]
    tr, va = split_demos(5)
    assert train == [f"demo_{i}" for i in tr] and valid == [f"demo_{i}" for i in va]
    assert len(valid) == 1 and not {*train, *valid} & {"play_0"}
    assert check(out) == []
    assert "env_args, rewards/dones, mask (train 4, valid 1)" in info(out)


def test_check_reports_bad_rewards_dones_and_masks(tmp_path: Path) -> None:
    out = written(tmp_path)
    with h5py.File(out, "r+") as f:
        del f["data/demo_0/rewards"]
        f["data/demo_0/rewards"] = np.zeros((3, 1), np.float32)  # (T, 1), not (T,)
        del f["data/demo_1/dones"]
        f["data/demo_1/dones"] = np.zeros(9, np.uint8)  # 9 steps in a 4-step demo
        f["data/demo_2/rewards"][-1] = 0.5
        del f["data/demo_3/dones"]  # rewards without dones
        del f["mask/valid"]
        f["mask/valid"] = np.array([b"play_0"])  # a play episode, the valid demo left out
        f["play/play_1/rewards"] = np.zeros(4, np.float32)
        f["data"].attrs["env_args"] = "{not json"
    problems = check(out)
    text = "\n".join(problems)
    assert "data/demo_0/rewards: shape (3, 1), expected (T,)" in text, text
    assert "data/demo_1: lengths disagree" in text and "dones=9" in text, text
    assert "data/demo_2/rewards: values other than 0 and 1" in text, text
    assert "data/demo_3/dones: missing" in text, text
    assert "mask/train and mask/valid must name every demonstration once" in text, text
    assert "play_0" in text, text
    assert "play/play_1/rewards: a play episode has no rewards" in text, text
    assert "env_args" in text and "not robomimic's JSON" in text, text
    assert all("\n" not in p for p in problems)


def test_check_accepts_an_old_file_and_info_names_the_upgrade(tmp_path: Path) -> None:
    old = old_file(written(tmp_path), tmp_path / "old.hdf5")
    assert check(old) == []
    assert "missing env_args, mask, rewards/dones (civil-data upgrade adds them)" in info(old)


def test_upgrade_adds_the_fields_and_keeps_everything_else(tmp_path: Path, capsys) -> None:
    new = written(tmp_path)
    old = old_file(new, tmp_path / "old.hdf5")
    before = contents(old)
    assert civil_data(["upgrade", str(old)]) == 0
    assert "added env_args; rewards and dones to 5 demonstrations" in capsys.readouterr().out
    after = contents(old)
    assert {k: after[k] for k in before} == before  # every old byte and attribute kept
    added = sorted(set(after) - set(before))
    assert added == sorted(
        ["data@env_args", "mask/train", "mask/valid"]
        + [f"data/demo_{i}/{k}" for i in range(5) for k in ("rewards", "dones")]
    )
    assert after == contents(new)  # as a new collection writes them
    assert check(old) == []
    assert not list(tmp_path.glob(".old.hdf5.tmp-*"))  # no copy left behind
    assert not (tmp_path / "old.hdf5.writer.lock").exists()
    # Once more: nothing to add, the file is not touched.
    stat = old.stat()
    assert civil_data(["upgrade", str(old)]) == 0
    assert "unchanged" in capsys.readouterr().out
    assert old.stat().st_ino == stat.st_ino and old.stat().st_mtime_ns == stat.st_mtime_ns


def test_upgrade_rewrites_masks_that_no_longer_split_the_demonstrations(tmp_path: Path) -> None:
    out = written(tmp_path)
    with h5py.File(out, "r+") as f:
        del f["mask/train"]
        f["mask/train"] = np.array([b"demo_0"])
    assert check(out) != []
    report = upgrade(out)
    assert report.masks == {"train": 4, "valid": 1} and not report.rewards_and_dones
    assert check(out) == []


def test_upgrade_waits_for_no_writer_and_leaves_unfinished_collections(
    tmp_path: Path, capsys
) -> None:
    old = old_file(written(tmp_path), tmp_path / "old.hdf5")
    before = contents(old)
    with DatasetLock(old):  # a collector appending to it
        assert civil_data(["upgrade", str(old)]) == 2
    assert "is being written by another process" in capsys.readouterr().err
    assert contents(old) == before
    unfinished = tmp_path / "index.hdf5"
    writer = DatasetWriter(unfinished, meta())
    writer.add(episode(3, 0))
    writer.close()  # the collector died: the file is an index of its parts
    assert civil_data(["upgrade", str(unfinished)]) == 2
    assert "index of an unfinished collection" in capsys.readouterr().err


def test_appending_to_an_old_file_gives_every_demonstration_the_fields(tmp_path: Path) -> None:
    old = old_file(written(tmp_path, demos=3, play=0), tmp_path / "old.hdf5")
    writer = DatasetWriter(old, meta(), append=True)
    writer.add(episode(6, 9))
    writer.consolidate()
    with Dataset(old) as ds:
        assert all("rewards" in ds.group(n) and "dones" in ds.group(n) for n in ds.names())
    assert check(old) == []


# ---------------------------------------------------------------- robomimic's loaders


def _init_obs_modalities() -> None:
    rm_obs.initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": ["state", "markers"], "rgb": ["static_image", "ego_image"]}}
    )


@needs_robomimic
@pytest.mark.slow
def test_robomimic_reads_a_collected_dataset(tiny_pick_dataset: Path, file_utils) -> None:
    path = str(tiny_pick_dataset)
    env = file_utils.get_env_metadata_from_dataset(path)
    assert env["env_name"] == SIMULATOR and env["type"] == ROBOMIMIC_ENV_TYPE
    assert env["env_kwargs"] == {"task": "pick", "control_hz": 10.0}
    with Dataset(tiny_pick_dataset) as ds:
        demos = ds.names()
        lengths = {n: int(ds.group(n).attrs["num_samples"]) for n in demos}
        plays = ds.names(play=True)
    assert len(demos) == 6 and len(plays) == 2
    tr, va = split_demos(6)
    split = {"train": [demos[i] for i in tr], "valid": [demos[i] for i in va]}
    for key, want in split.items():
        assert file_utils.get_demos_for_filter_key(path, key) == want
    _init_obs_modalities()
    shape = file_utils.get_shape_metadata_from_dataset(path, ["state", "static_image"])
    assert shape["ac_dim"] == 8 and shape["all_shapes"]["static_image"] == [3, 200, 200]

    for key, want in split.items():
        data = rm_dataset.SequenceDataset(
            hdf5_path=path,
            obs_keys=("state", "static_image", "ego_image", "markers"),
            dataset_keys=("actions", "rewards", "dones"),
            seq_length=5,
            hdf5_cache_mode="low_dim",
            filter_by_attribute=key,
            load_next_obs=False,
        )
        assert data.demos == want and not set(data.demos) & set(plays)
        assert len(data) == sum(lengths[n] for n in want)
        last = data[len(data) - 1]  # the last step of the split's last demonstration
        assert last["actions"].shape == (5, 8) and last["obs"]["static_image"].shape == (
            5,
            200,
            200,
            3,
        )
        assert last["rewards"][0] == 1.0 and last["dones"][0] == 1  # a successful demo's end
        first = data[0]
        assert first["rewards"].tolist() == [0.0] * 5
        with h5py.File(tiny_pick_dataset) as f:
            np.testing.assert_array_equal(first["obs"]["state"], f[f"data/{want[0]}/obs/state"][:5])


@needs_robomimic
def test_robomimic_reads_an_upgraded_old_file(tmp_path: Path, file_utils) -> None:
    old = old_file(written(tmp_path, demos=4), tmp_path / "old.hdf5")
    with pytest.raises(KeyError):  # what robomimic made of our files before
        file_utils.get_env_metadata_from_dataset(str(old))
    upgrade(old)
    assert file_utils.get_env_metadata_from_dataset(str(old))["env_kwargs"]["task"] == "pick"
    _init_obs_modalities()
    data = rm_dataset.SequenceDataset(
        hdf5_path=str(old),
        obs_keys=("state",),
        dataset_keys=("actions", "rewards", "dones"),
        filter_by_attribute="valid",
        load_next_obs=False,
    )
    _, va = split_demos(4)
    assert data.demos == [f"demo_{i}" for i in va]


@pytest.mark.slow
def test_upgrading_a_collected_file_as_it_was_written_before_gives_what_collect_writes(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    old = old_file(tiny_pick_dataset, tmp_path / "old.hdf5")
    assert civil_data(["check", str(old)]) == 0
    upgrade(old)
    assert contents(old) == contents(tiny_pick_dataset)
