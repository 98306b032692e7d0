"""The on-disk dataset: HDF5 that robomimic's loaders read, with CIVIL's extra keys.

The collector writes it and the trainer reads it; this module needs only numpy and h5py
(no torch, no pybullet). Layout of a finished file::

    /data                       attrs: format_version, task, frame_rate_hz, cameras (JSON:
                                       size, intrinsics K, extrinsics), marker_dim,
                                       marked, relevant, state_names, action_names, total,
                                       env_args (JSON, for robomimic: ``env_args()``)
    /data/demo_N                attrs: num_samples, scenario (JSON), prompts (JSON),
                                       relevant (JSON), seen, success, source_index,
                                       action_noise (rad/s std of the perturbation of the
                                       executed actions; the recorded ones are the expert's)
    /data/demo_N/actions        (T, 8) float32   u: 7 joint velocities rad/s + gripper 0/1
    /data/demo_N/rewards        (T,) float32     1 at the last step of a successful demo, else 0
    /data/demo_N/dones          (T,) uint8       1 at the last step (the episode ends), else 0
    /data/demo_N/obs/state      (T, 8) float32   x: 7 joint angles rad + gripper width m
    /data/demo_N/obs/static_image (T, 200, 200, 3) uint8
    /data/demo_N/obs/ego_image  (T, 84, 84, 3) uint8
    /data/demo_N/obs/markers    (T, d_b) float32 b: per marked object [x y z rx ry rz] in
                                       the static camera frame (m, rotation vector rad);
                                       NaN where the object was not seen
    /data/demo_N/obs/static_boxes, ego_boxes  (T, K, 4) float32 [x0 y0 x1 y1] px of the
                                       relevant objects (NaN where not visible)
    /data/demo_N/obs/static_mask, ego_mask    (T, H, W) uint8: 1 inside those boxes
    /data/demo_N/obs/ego_pose   (T, 4, 4) float32 world-from-camera of the hand camera
    /play/play_N/...            the same obs, no actions (nor rewards, dones)
    /mask/train, /mask/valid    (n,) bytes: the demo_N names of each split, by whole
                                       episode (``split_demos``); play episodes are in
                                       neither

What robomimic's loaders read (``robomimic.utils.file_utils.get_env_metadata_from_dataset``,
``robomimic.utils.dataset.SequenceDataset`` with ``filter_by_attribute="train"`` or
``"valid"``): /data/demo_N with ``num_samples``, ``obs/<key>``, ``actions``, ``rewards``,
``dones``; /mask; ``env_args``. No ``next_obs`` is stored (it would double the file):
open it with ``SequenceDataset(..., load_next_obs=False)``. A file written before these
fields existed gets them from ``civil-data upgrade FILE`` (civil.dataset.upgrade).

Physical bounds: ``civil-data check`` (and civil-train before it trains) refuses values
no recording of an arm can hold, a unit error or a corrupt buffer (1e30), with bounds far
outside the Franka's ranges so that only such data fails them (``bounds()``):

    state          joint angles within +-2 pi rad (a full turn; the Panda's span +-2.9 rad),
                   gripper width -0.01 to 1 m (the Panda's opens 0.08 m)
    actions        joint velocities within +-10 rad/s (the Panda's dq_max is at most 2.61),
                   the gripper command 0 to 1
    markers        positions within +-10 m, rotation vector components within +-2 pi rad
    ego_pose       every entry within +-10 (rotation entries are at most 1; translation m)
    *_boxes        pixel coordinates within one image's size beyond each edge

Crash safety: while a collection runs, every episode is its own small file in
``<out>.parts/`` (written to a temporary name, fsynced, renamed), and ``<out>`` is an
index whose groups are HDF5 external links to them, itself replaced atomically after each
episode. Whatever kills the collector, ``<out>`` is a readable dataset of the episodes
completed so far. A clean finish consolidates everything into one self-contained file.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT_VERSION = 1
STATE_NAMES = [f"q{i}" for i in range(1, 8)] + ["gripper_width"]
ACTION_NAMES = [f"dq{i}" for i in range(1, 8)] + ["gripper"]
IMAGE_KEYS = ("static_image", "ego_image")
CAMERA_OF = {"static_image": "static", "ego_image": "ego"}


class DatasetError(ValueError):
    """A dataset file that is missing, unreadable, or not in this format."""


class DatasetBusy(DatasetError):
    """Another writer holds the dataset's lock."""


@dataclass(frozen=True)
class CameraInfo:
    width: int
    height: int
    K: list[list[float]]  # 3x3 intrinsics, px
    world_from_camera: list[list[float]] | None  # 4x4 for a fixed camera; None if it moves
    # 4x4 for a camera fixed to the hand: its pose in the hand's frame (panda_hand), camera
    # axes OpenCV's; None for a fixed camera, or where the recording did not say.
    hand_from_camera: list[list[float]] | None = None

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraInfo size must be positive, got {self.width}x{self.height}")
        if np.asarray(self.K).shape != (3, 3):
            raise ValueError(f"CameraInfo.K must be 3x3, got {np.asarray(self.K).shape}")
        for name in ("world_from_camera", "hand_from_camera"):
            pose = getattr(self, name)
            if pose is not None and (
                np.asarray(pose).shape != (4, 4) or not np.all(np.isfinite(pose))
            ):
                raise ValueError(f"CameraInfo.{name} must be null or a finite 4x4 matrix")


@dataclass(frozen=True)
class DatasetMeta:
    task: str
    frame_rate_hz: float
    cameras: dict[str, CameraInfo]
    marked: tuple[str, ...]  # objects whose marker poses make up b, in order
    relevant: tuple[str, ...]  # objects whose boxes are stored, in order
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if not (self.frame_rate_hz > 0):
            raise ValueError(
                f"DatasetMeta.frame_rate_hz must be positive, got {self.frame_rate_hz}"
            )
        if set(self.cameras) != {"static", "ego"}:
            raise ValueError(
                f"DatasetMeta.cameras must be static and ego, got {sorted(self.cameras)}"
            )

    @property
    def marker_dim(self) -> int:
        return 6 * len(self.marked)

    def write_attrs(self, attrs: h5py.AttributeManager) -> None:
        attrs["format_version"] = self.format_version
        attrs["task"] = self.task
        attrs["frame_rate_hz"] = self.frame_rate_hz
        attrs["cameras"] = json.dumps({k: v.__dict__ for k, v in self.cameras.items()})
        attrs["marker_dim"] = self.marker_dim
        attrs["marked"] = json.dumps(list(self.marked))
        attrs["relevant"] = json.dumps(list(self.relevant))
        attrs["state_names"] = json.dumps(STATE_NAMES)
        attrs["action_names"] = json.dumps(ACTION_NAMES)
        attrs["env_args"] = json.dumps(env_args(self))

    @classmethod
    def from_attrs(cls, attrs: h5py.AttributeManager, where: str) -> DatasetMeta:
        try:
            version = int(attrs["format_version"])
            if version != FORMAT_VERSION:
                raise DatasetError(
                    f"{where}: dataset format {version}, this version reads {FORMAT_VERSION}"
                )
            cams = json.loads(attrs["cameras"])
            return cls(
                task=str(attrs["task"]),
                frame_rate_hz=float(attrs["frame_rate_hz"]),
                cameras={k: CameraInfo(**v) for k, v in cams.items()},
                marked=tuple(json.loads(attrs["marked"])),
                relevant=tuple(json.loads(attrs["relevant"])),
            )
        except KeyError as exc:
            raise DatasetError(f"{where}: missing dataset attribute {exc}") from None
        except (TypeError, ValueError, json.JSONDecodeError) as exc:
            if isinstance(exc, DatasetError):
                raise
            raise DatasetError(f"{where}: bad dataset attributes ({exc})") from None


@dataclass
class Episode:
    """One recorded episode; ``actions`` is None for play data."""

    state: np.ndarray  # (T, 8) float32
    static_image: np.ndarray  # (T, 200, 200, 3) uint8
    ego_image: np.ndarray  # (T, 84, 84, 3) uint8
    markers: np.ndarray  # (T, d_b) float32
    static_boxes: np.ndarray  # (T, K, 4) float32
    ego_boxes: np.ndarray  # (T, K, 4) float32
    static_mask: np.ndarray  # (T, 200, 200) uint8
    ego_mask: np.ndarray  # (T, 84, 84) uint8
    ego_pose: np.ndarray  # (T, 4, 4) float32
    actions: np.ndarray | None = None  # (T, 8) float32
    attrs: dict[str, Any] = field(default_factory=dict)

    OBS_KEYS = (
        "state",
        "static_image",
        "ego_image",
        "markers",
        "static_boxes",
        "ego_boxes",
        "static_mask",
        "ego_mask",
        "ego_pose",
    )

    def __len__(self) -> int:
        return len(self.state)


# ---------------------------------------------------------------- what robomimic reads

# robomimic's EnvType.GYM_TYPE. Its loaders only carry ``env_args`` along; the type decides
# which env class robomimic would build for a rollout. ROBOSUITE_TYPE (1) would have its
# code treat the kwargs as robosuite's (controller configs, camera names), IG_MOMART (3)
# as iGibson's; GYM_TYPE assumes nothing beyond a name. robomimic cannot build our
# simulator from it (its EnvGym calls ``gym.make(env_name)``, which no gym registry knows):
# rollouts are civil-eval's.
ROBOMIMIC_ENV_TYPE = 2
SIMULATOR = "civil-sim"  # PyBullet Franka Panda, civil.sim_robot.env.SimEnv
# The validation split civil-train makes with its defaults (TrainConfig.val_fraction and
# seed; civil.trainer.data.split_episodes): the same rule, so that robomimic's valid demos
# are the trainer's.
VAL_FRACTION = 0.1
SPLIT_SEED = 0
MASK_KEYS = ("train", "valid")


def env_args(meta: DatasetMeta) -> dict[str, Any]:
    """robomimic's ``data.attrs["env_args"]``: our simulator, the task and the env's
    keyword arguments (``SimEnv(control_hz=...)``, the task its scenarios are drawn from)."""
    return {
        "env_name": SIMULATOR,
        "type": ROBOMIMIC_ENV_TYPE,
        "env_kwargs": {"task": meta.task, "control_hz": meta.frame_rate_hz},
    }


def rewards_and_dones(n: int, success: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sparse (T,) rewards, 1 at the last step of a successful demonstration, and (T,)
    dones, 1 at the last step of every one (robomimic's ``done_mode`` 2: at success and at
    the end)."""
    rewards = np.zeros(n, np.float32)
    dones = np.zeros(n, np.uint8)
    if n:
        rewards[-1] = float(bool(success))
        dones[-1] = 1
    return rewards, dones


def split_demos(n: int) -> tuple[list[int], list[int]]:
    """Indices of the training and validation demonstrations among ``n`` (in ``demo_N``
    order): whole episodes, the trainer's split with its default fraction and seed."""
    order = np.random.default_rng(SPLIT_SEED).permutation(n).tolist()
    n_val = round(VAL_FRACTION * n)
    if n >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, n - 1)
    return sorted(order[n_val:]), sorted(order[:n_val])


def masks(names: list[str]) -> dict[str, list[str]]:
    """The demonstration names of ``mask/train`` and ``mask/valid`` for the demonstrations
    ``names`` (in ``demo_N`` order)."""
    train, valid = split_demos(len(names))
    return {"train": [names[i] for i in train], "valid": [names[i] for i in valid]}


def write_masks(f: h5py.File, names: list[str]) -> None:
    """(Re)write ``/mask`` of an open file for its demonstrations ``names``."""
    if "mask" in f:
        del f["mask"]
    group = f.create_group("mask")
    for key, chosen in masks(names).items():
        width = max((len(n) for n in chosen), default=1)
        group.create_dataset(key, data=np.array(chosen, dtype=f"S{width}"))


def write_rewards_and_dones(group: h5py.Group, n: int, success: bool) -> None:
    rewards, dones = rewards_and_dones(n, success)
    group.create_dataset("rewards", data=rewards)
    group.create_dataset("dones", data=dones)


# ---------------------------------------------------------------- writing

_COMPRESS = {"static_image", "ego_image", "static_mask", "ego_mask"}


def _write_episode(group: h5py.Group, ep: Episode, play: bool) -> None:
    obs = group.create_group("obs")
    for key in Episode.OBS_KEYS:
        value = np.asarray(getattr(ep, key))
        if key in _COMPRESS:
            obs.create_dataset(key, data=value, compression="lzf", chunks=(1, *value.shape[1:]))
        else:
            obs.create_dataset(key, data=value)
    if ep.actions is not None:
        group.create_dataset("actions", data=np.asarray(ep.actions, dtype=np.float32))
    if not play:
        write_rewards_and_dones(group, len(ep), bool(ep.attrs.get("success", False)))
    group.attrs["num_samples"] = len(ep)
    for k, v in ep.attrs.items():
        group.attrs[k] = (
            v if isinstance(v, str | int | float | bool | np.generic) else json.dumps(v)
        )


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_h5(path: Path) -> tuple[Path, Path]:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    return tmp, path


class DatasetLock:
    """One writer at a time on a dataset: ``<out>.writer.lock``, flock'ed while held,
    holding the writer's pid, and removed on release. A second writer is refused at once
    (``DatasetBusy``), never made to wait. A writer killed mid-way leaves the file but not
    the lock (the kernel drops it with the process), and the next writer takes it. (A
    caller may serialise its collections with a lock of its own, as bench/reproduce.py
    does on ``<out>.lock``: another name, so the two never meet.)"""

    def __init__(self, dataset: Path) -> None:
        self.dataset = Path(dataset)
        self.path = self.dataset.with_name(self.dataset.name + ".writer.lock")
        self._fh: Any = None

    @property
    def held(self) -> bool:
        return self._fh is not None

    def acquire(self) -> DatasetLock:
        if self.held:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fh = open(self.path, "a+")  # noqa: SIM115 (held open for as long as the lock)
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                fh.seek(0)
                holder = fh.read().strip()
                fh.close()
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                raise DatasetBusy(
                    f"{self.dataset} is being written by another process"
                    + (f" (pid {holder})" if holder.isdigit() else "")
                    + f": wait for it to finish, or choose another --out ({self.path} is its lock)"
                ) from None
            try:
                same = os.stat(self.path).st_ino == os.fstat(fh.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            fh.close()  # locked a file its last holder removed on release: take the new one
        fh.truncate(0)
        fh.write(str(os.getpid()))
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        if self._fh is None:
            return
        self.path.unlink(missing_ok=True)  # before unlocking: a waiter then sees it went
        self._fh.close()
        self._fh = None

    def __enter__(self) -> DatasetLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


class DatasetWriter:
    """Adds episodes to a dataset so that an interruption at any moment leaves a
    readable file with every episode completed so far (see the module docstring).

    The writer holds the dataset's lock (``DatasetLock``) from its start until
    ``consolidate`` or ``close``; a second writer on the same file is refused. A ``lock``
    the caller acquired is the caller's to release."""

    def __init__(
        self,
        path: Path,
        meta: DatasetMeta,
        append: bool = False,
        lock: DatasetLock | None = None,
    ) -> None:
        self.path = Path(path)
        self.parts = self.path.with_name(self.path.name + ".parts")
        self.meta = meta
        if lock is not None and (not lock.held or lock.dataset != self.path):
            raise ValueError(f"DatasetWriter: the lock given is not held on {self.path}")
        self._own_lock = None if lock is not None else DatasetLock(self.path)
        self._lock = lock or self._own_lock
        self._refuse(append)
        self._lock.acquire()
        try:
            self._refuse(append)  # again, now that no other writer can change it
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.parts.mkdir(exist_ok=True)
            self._links: dict[str, list[tuple[str, str, str, int]]] = {"data": [], "play": []}
            if self.path.exists():
                self._adopt_existing()
            self._write_index()
        except BaseException:
            self.close()
            raise

    def _refuse(self, append: bool) -> None:
        if self.path.exists() and not append:
            raise DatasetError(
                f"{self.path} exists: pass --append to continue it, or choose another --out"
            )
        if self.path.is_symlink():
            # Appending moves the file into <out>.parts/; a link moved there stops pointing
            # where it did (a relative one) and the data would seem lost.
            raise DatasetError(
                f"{self.path} is a symbolic link: write to a copy, or to {self.path.resolve()}"
            )

    def close(self) -> None:
        """Release the lock this writer took (the file stays a readable index)."""
        if self._own_lock is not None:
            self._own_lock.release()

    # Existing content: a consolidated file becomes one more part; an index is re-read.
    def _adopt_existing(self) -> None:
        try:
            with h5py.File(self.path, "r") as f:
                old = DatasetMeta.from_attrs(f["data"].attrs, str(self.path))
                is_index = bool(f.attrs.get("civil_index", False))
        except OSError as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        for name in ("task", "frame_rate_hz", "marked", "relevant"):
            if getattr(old, name) != getattr(self.meta, name):
                raise DatasetError(
                    f"cannot append: {self.path} has {name}={getattr(old, name)!r}, "
                    f"this collection {getattr(self.meta, name)!r}"
                )
        if not is_index:
            base = self.parts / f"base-{len(list(self.parts.glob('base-*.h5')))}.h5"
            os.replace(self.path, base)
        for stale in self.parts.glob(".*.tmp-*"):
            stale.unlink()  # a part that was being written when the last run died
        for part in sorted(self.parts.glob("*.h5")):
            with h5py.File(part, "r") as f:
                for top in ("data", "play"):
                    for name in sorted(f.get(top, {}), key=_episode_number):
                        n = int(f[f"{top}/{name}"].attrs["num_samples"])
                        self._links[top].append((name, part.name, f"/{top}/{name}", n))

    def _next_name(self, top: str) -> str:
        prefix = "demo" if top == "data" else "play"
        used = [_episode_number(link[0]) for link in self._links[top]]
        return f"{prefix}_{max(used, default=-1) + 1}"

    def add(self, episode: Episode, play: bool = False) -> str:
        """Write one episode durably; returns its group name (``demo_N`` or ``play_N``)."""
        top = "play" if play else "data"
        if not self._lock.held:
            raise ValueError(f"{self.path}: this writer is closed (its lock was released)")
        if not play and episode.actions is None:
            raise ValueError("a demonstration needs actions")
        name = self._next_name(top)
        tmp, final = _atomic_h5(self.parts / f"{top}-{name}.h5")
        with h5py.File(tmp, "w") as f:
            _write_episode(f.create_group(f"{top}/{name}"), episode, play)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        fsync_dir(self.parts)
        self._links[top].append((name, final.name, f"/{top}/{name}", len(episode)))
        self._write_index()
        return name

    def _write_index(self) -> None:
        tmp, final = _atomic_h5(self.path)
        with h5py.File(tmp, "w") as f:
            f.attrs["civil_index"] = True
            data = f.create_group("data")
            self.meta.write_attrs(data.attrs)
            f.create_group("play")
            for top, links in self._links.items():
                for name, part, inner, _ in links:
                    f[f"{top}/{name}"] = h5py.ExternalLink(f"{self.parts.name}/{part}", inner)
            data.attrs["total"] = sum(link[3] for link in self._links["data"])
            write_masks(f, sorted((link[0] for link in self._links["data"]), key=_episode_number))
        os.replace(tmp, final)
        fsync_dir(self.path.parent)

    @property
    def counts(self) -> tuple[int, int]:
        return len(self._links["data"]), len(self._links["play"])

    def consolidate(self) -> None:
        """Copy every episode into one self-contained file and remove the parts.

        A finished file appended to with nothing added (its adopted copy the only part:
        every episode added is a part of its own) is put back as it was, the same file,
        not a copy, so a hard link to it still is one. The writer's own lock is released
        then, whether or not it succeeded."""
        try:
            self._consolidate()
        finally:
            self.close()

    def _consolidate(self) -> None:
        parts = sorted(self.parts.glob("*.h5"))
        if len(parts) == 1 and parts[0].name.startswith("base-"):
            os.replace(parts[0], self.path)
            fsync_dir(self.path.parent)
            shutil.rmtree(self.parts)
            return
        tmp, final = _atomic_h5(self.path)
        with h5py.File(self.path, "r") as src, h5py.File(tmp, "w") as dst:
            data = dst.create_group("data")
            for k, v in src["data"].attrs.items():
                data.attrs[k] = v
            dst.create_group("play")
            for top in ("data", "play"):
                for name in sorted(src[top], key=_episode_number):
                    src.copy(src[f"{top}/{name}"], dst[top], name=name)
            names = sorted(dst["data"], key=_episode_number)
            for name in names:  # demonstrations appended to a file older than these fields
                g = dst[f"data/{name}"]
                if "rewards" not in g and "dones" not in g:
                    n = int(g.attrs["num_samples"])
                    write_rewards_and_dones(g, n, bool(g.attrs.get("success", False)))
            write_masks(dst, names)
        os.replace(tmp, final)
        fsync_dir(self.path.parent)
        shutil.rmtree(self.parts)


def _episode_number(name: str) -> int:
    try:
        return int(name.rsplit("_", 1)[1])
    except (IndexError, ValueError):
        return -1


# ---------------------------------------------------------------- reading


class Dataset:
    """Read access to a dataset file (finished, or the index of a collection in progress)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: no such dataset file")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 file ({_first(exc)})") from None
        if "data" not in self._f:
            self._f.close()
            raise DatasetError(f"{self.path}: no /data group; not a civil dataset")
        try:
            self.meta = DatasetMeta.from_attrs(self._top("data").attrs, str(self.path))
        except DatasetError:
            self._f.close()
            raise

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def _top(self, name: str) -> h5py.Group:
        """``/data`` or ``/play``; one that is a link to nowhere is a DatasetError."""
        try:
            return self._f[name]
        except (KeyError, OSError) as exc:
            raise DatasetError(f"{self.path}: /{name} unreadable ({_first(exc)})") from None

    def names(self, play: bool = False) -> list[str]:
        top = "play" if play else "data"
        if top not in self._f:
            return []
        return sorted(self._top(top), key=_episode_number)

    def group(self, name: str, play: bool = False) -> h5py.Group:
        return self._f[f"{'play' if play else 'data'}/{name}"]

    def episode(self, name: str, play: bool = False) -> Episode:
        g = self.group(name, play)
        obs = g["obs"]
        arrays = {k: obs[k][()] for k in Episode.OBS_KEYS}
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items()}
        actions = g["actions"][()] if "actions" in g else None
        return Episode(**arrays, actions=actions, attrs=attrs)

    def episodes(self, play: bool = False) -> Iterator[tuple[str, Episode]]:
        for name in self.names(play):
            yield name, self.episode(name, play)


def _first(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def expected_shapes(meta: DatasetMeta) -> dict[str, tuple[int, ...]]:
    """Per-step shape and the dtype kind of every key (T excluded)."""
    s, e = meta.cameras["static"], meta.cameras["ego"]
    k = len(meta.relevant)
    return {
        "state": (len(STATE_NAMES),),
        "static_image": (s.height, s.width, 3),
        "ego_image": (e.height, e.width, 3),
        "markers": (meta.marker_dim,),
        "static_boxes": (k, 4),
        "ego_boxes": (k, 4),
        "static_mask": (s.height, s.width),
        "ego_mask": (e.height, e.width),
        "ego_pose": (4, 4),
        "actions": (len(ACTION_NAMES),),
    }


_DTYPES = {
    "static_image": np.uint8,
    "ego_image": np.uint8,
    "static_mask": np.uint8,
    "ego_mask": np.uint8,
}
_NAN_ALLOWED = {"markers", "static_boxes", "ego_boxes"}


TURN = 2 * math.pi  # rad


@dataclass(frozen=True)
class Bounds:
    """Inclusive per-element bounds of one key's per-step value, with each element's name
    and unit for the message (the module docstring gives the reasons)."""

    low: np.ndarray
    high: np.ndarray
    labels: np.ndarray  # str, e.g. "dq1 rad/s"


def bounds(meta: DatasetMeta) -> dict[str, Bounds]:
    """The physical bounds of every float key of the format (see the module docstring)."""

    def per_column(cols: list[tuple[str, float, float, str]]) -> Bounds:
        return Bounds(
            np.array([c[1] for c in cols]),
            np.array([c[2] for c in cols]),
            np.array([f"{c[0]} {c[3]}".strip() for c in cols]),
        )

    joints = [(n, -TURN, TURN, "rad") for n in STATE_NAMES[:7]]
    speeds = [(n, -10.0, 10.0, "rad/s") for n in ACTION_NAMES[:7]]
    marker = [(f"{a}", -10.0, 10.0, "m") for a in "xyz"]
    marker += [(f"r{a}", -TURN, TURN, "rad") for a in "xyz"]
    out = {
        "state": per_column([*joints, (STATE_NAMES[7], -0.01, 1.0, "m")]),
        "actions": per_column([*speeds, (ACTION_NAMES[7], 0.0, 1.0, "")]),
        "markers": per_column(
            [(f"{obj} {n}", lo, hi, u) for obj in meta.marked for n, lo, hi, u in marker]
        ),
        "ego_pose": Bounds(
            np.full((4, 4), -10.0), np.full((4, 4), 10.0), np.full((4, 4), "ego_pose")
        ),
    }
    k = len(meta.relevant)
    for cam in ("static", "ego"):
        c = meta.cameras[cam]
        size = np.array([c.width, c.height, c.width, c.height], float)
        names = np.array(
            [[f"{obj} {n} px" for n in ("x0", "y0", "x1", "y1")] for obj in meta.relevant]
        )
        out[f"{cam}_boxes"] = Bounds(
            np.tile(-size, (k, 1)), np.tile(2 * size, (k, 1)), names.reshape(k, 4)
        )
    return out


def check(path: Path) -> list[str]:
    """Every problem found in a dataset, one line each; an empty list means it is sound."""
    try:
        ds = Dataset(path)
    except DatasetError as exc:
        return [str(exc)]
    problems: list[str] = []
    with ds:
        shapes = expected_shapes(ds.meta)
        limits = bounds(ds.meta)
        names = {}
        for play in (False, True):
            try:
                names[play] = ds.names(play)
            except DatasetError as exc:
                problems.append(str(exc))
                names[play] = []
        if not names[False] and not problems:
            problems.append(f"{path}: no demonstrations in /data")
        unreadable: set[str] = set()
        for play in (False, True):
            for name in names[play]:
                where = f"{'play' if play else 'data'}/{name}"
                try:
                    g = ds.group(name, play)
                    problems.extend(_check_group(g, where, shapes, limits, play))
                except (KeyError, OSError) as exc:
                    problems.append(f"{where}: unreadable ({_first(exc)})")
                    unreadable.add(name)
        try:
            readable = [n for n in names[False] if n not in unreadable]  # reported once
            problems.extend(_check_robomimic(ds._f, Path(path), readable, unreadable))
        except (KeyError, OSError) as exc:
            problems.append(f"{path}: env_args or mask unreadable ({_first(exc)})")
    return problems


def _check_group(
    g: h5py.Group,
    where: str,
    shapes: dict[str, tuple[int, ...]],
    limits: dict[str, Bounds],
    play: bool,
) -> list[str]:
    problems: list[str] = []
    if "obs" not in g:
        return [f"{where}: no obs group"]
    n = g.attrs.get("num_samples")
    keys = [*Episode.OBS_KEYS] + ([] if play else ["actions"])
    lengths = {}
    for key in keys:
        path = key if key == "actions" else f"obs/{key}"
        if path not in g:
            problems.append(f"{where}/{path}: missing")
            continue
        d = g[path]
        lengths[key] = d.shape[0] if d.ndim else 0
        if d.shape[1:] != shapes[key]:
            problems.append(
                f"{where}/{path}: shape {d.shape}, expected (T, {', '.join(map(str, shapes[key]))})"
            )
            continue
        want = _DTYPES.get(key, np.float32)
        if d.dtype != want:
            problems.append(f"{where}/{path}: dtype {d.dtype}, expected {np.dtype(want)}")
            continue
        if want != np.float32:
            continue
        values = d[()]
        if key not in _NAN_ALLOWED and not np.all(np.isfinite(values)):
            problems.append(f"{where}/{path}: {int(np.sum(~np.isfinite(values)))} NaN/inf values")
        elif key in limits:
            problems.extend(_check_bounds(values, limits[key], f"{where}/{path}"))
    problems.extend(_check_rewards_and_dones(g, where, lengths, play))
    if lengths and len(set(lengths.values())) > 1:
        detail = ", ".join(f"{k}={v}" for k, v in lengths.items())
        problems.append(f"{where}: lengths disagree ({detail})")
    if n is not None and lengths and any(v != n for v in lengths.values()):
        problems.append(
            f"{where}: num_samples={n} but arrays have {sorted(set(lengths.values()))} steps"
        )
    if lengths and min(lengths.values()) == 0:
        problems.append(f"{where}: empty episode")
    try:
        _prompts(g, where)
    except DatasetError as exc:
        problems.append(str(exc))
    return problems


# robomimic's per-step keys: optional (a file older than them has none), checked if there.
_SPARSE = {"rewards": np.float32, "dones": np.uint8}


def _check_rewards_and_dones(
    g: h5py.Group, where: str, lengths: dict[str, int], play: bool
) -> list[str]:
    """Shapes, dtypes and values of a demonstration's ``rewards`` and ``dones``; their
    lengths join ``lengths`` so that a length that disagrees with the episode's is
    reported. Play episodes have neither."""
    present = [k for k in _SPARSE if k in g]
    if play:
        return [f"{where}/{k}: a play episode has no {k}" for k in present]
    if len(present) == 1:
        missing = next(k for k in _SPARSE if k not in g)
        return [f"{where}/{missing}: missing ({present[0]} is there; civil-data upgrade adds it)"]
    problems: list[str] = []
    for key in present:
        d = g[key]
        if d.ndim != 1:
            problems.append(f"{where}/{key}: shape {d.shape}, expected (T,)")
            continue
        lengths[key] = d.shape[0]
        if d.dtype != _SPARSE[key]:
            problems.append(f"{where}/{key}: dtype {d.dtype}, expected {np.dtype(_SPARSE[key])}")
            continue
        values = d[()]
        if not np.all((values == 0) | (values == 1)):
            problems.append(f"{where}/{key}: values other than 0 and 1 (sparse, from success)")
    return problems


def _check_robomimic(f: h5py.File, path: Path, demos: list[str], skip: set[str]) -> list[str]:
    """``env_args`` and ``/mask``, where the file has them."""
    masks = mask_problems(f, path, demos, skip) if "mask" in f else []
    return _env_args_problems(f, path) + masks


def _env_args_problems(f: h5py.File, path: Path) -> list[str]:
    raw = f["data"].attrs.get("env_args")
    if raw is None:
        return []
    try:
        env = json.loads(raw)
        ok = isinstance(env, dict) and isinstance(env.get("env_kwargs"), dict)
        ok = ok and isinstance(env.get("env_name"), str) and env.get("type") in (1, 2, 3)
    except (TypeError, ValueError):
        ok = False
    if ok:
        return []
    return [
        f"{path}: data.attrs['env_args'] is not robomimic's JSON (env_name, type 1-3, env_kwargs)"
    ]


def mask_problems(
    f: h5py.File, path: Path, demos: list[str], skip: frozenset[str] | set[str] = frozenset()
) -> list[str]:
    """What is wrong with ``/mask`` of an open file whose demonstrations are ``demos``
    (in ``demo_N`` order): it must split them, and nothing else (never play episodes),
    into ``train`` and ``valid``, each a 1-D array of names as bytes. Names in ``skip``
    (demonstrations reported unreadable) are left out of the comparison."""
    if "mask" not in f:
        return [f"{path}: no /mask group"]
    problems: list[str] = []
    chosen: dict[str, list[str]] = {}
    for key in MASK_KEYS:
        d = f["mask"].get(key)
        if not isinstance(d, h5py.Dataset) or d.ndim != 1 or d.dtype.kind != "S":
            problems.append(f"{path}: mask/{key} missing or not a 1-D array of names (bytes)")
            continue
        chosen[key] = [v.decode("utf-8", "replace") for v in d[()]]
    if problems:
        return problems
    both = [n for n in chosen["train"] + chosen["valid"] if n not in skip]
    if sorted(both, key=_episode_number) != demos:
        unknown = sorted(set(both) - set(demos))
        left = sorted(set(demos) - set(both))
        problems.append(
            f"{path}: mask/train and mask/valid must name every demonstration once "
            f"(unknown or play: {unknown[:3]}, in neither: {left[:3]}, "
            f"named twice: {len(both) - len(set(both))}); civil-data upgrade rewrites them"
        )
    return problems


def _check_bounds(values: np.ndarray, b: Bounds, where: str) -> list[str]:
    """One line if any value lies outside its bounds (NaN, where allowed, is no value)."""
    with np.errstate(invalid="ignore"):
        outside = (values < b.low) | (values > b.high)  # NaN compares False
    if not outside.any():
        return []
    excess = np.where(outside, np.maximum(b.low - values, values - b.high), -np.inf)
    worst = np.unravel_index(int(np.argmax(excess)), values.shape)
    col = worst[1:]
    return [
        f"{where}: {int(outside.sum())} values outside the physical bounds, e.g. step "
        f"{worst[0]} {b.labels[col]} = {values[worst]:.3g} (allowed {b.low[col]:g} to "
        f"{b.high[col]:g}; civil.dataset.format.bounds)"
    ]


def _prompts(g: h5py.Group, where: str) -> list[str]:
    raw = g.attrs.get("prompts", "[]")
    try:
        prompts = json.loads(raw)
    except (TypeError, ValueError):
        prompts = None
    if not isinstance(prompts, list) or not all(isinstance(p, str) for p in prompts):
        shown = str(raw)[:40].replace("\n", " ")
        raise DatasetError(f"{where}: prompts is not a JSON list of strings ({shown!r})")
    return prompts


def _robomimic_summary(ds: Dataset, demos: list[h5py.Group]) -> str:
    f = ds._f
    missing = [
        k
        for k, ok in (("env_args", "env_args" in f["data"].attrs), ("mask", "mask" in f))
        if not ok
    ]
    if any("rewards" not in g for g in demos):
        missing.append("rewards/dones")
    if missing:
        return f"missing {', '.join(missing)} (civil-data upgrade adds them)"
    sizes = ", ".join(f"{k} {f['mask'][k].shape[0]}" for k in MASK_KEYS if k in f["mask"])
    return f"env_args, rewards/dones, mask ({sizes})"


def info(path: Path) -> str:
    """A human-readable summary of a dataset."""
    with Dataset(path) as ds:
        try:
            return _info(ds, path)
        except (KeyError, OSError, ValueError) as exc:
            if isinstance(exc, DatasetError):
                raise
            raise DatasetError(
                f"{path}: unreadable ({_first(exc)}); civil-data check lists every problem"
            ) from None


def _info(ds: Dataset, path: Path) -> str:
    m = ds.meta
    demos = [ds.group(n) for n in ds.names()]
    plays = [ds.group(n, play=True) for n in ds.names(play=True)]
    steps = [int(g.attrs["num_samples"]) for g in demos]
    seen = sum(bool(g.attrs.get("seen", False)) for g in demos)
    lines = [
        f"{path}",
        f"  task {m.task}, {m.frame_rate_hz:g} Hz, format {m.format_version}",
        f"  demonstrations {len(demos)} ({sum(steps)} steps, "
        f"{min(steps, default=0)}-{max(steps, default=0)} per episode; target region seen: {seen})",
        f"  play episodes {len(plays)} ({sum(int(g.attrs['num_samples']) for g in plays)} steps)",
        "  cameras " + ", ".join(f"{k} {v.width}x{v.height}" for k, v in m.cameras.items()),
        f"  markers d_b={m.marker_dim} on {', '.join(m.marked)}",
        f"  relevant objects {', '.join(m.relevant)}",
        "  robomimic's loaders: " + _robomimic_summary(ds, demos),
    ]
    if demos:
        prompts = sorted({p for g in demos for p in _prompts(g, g.name.lstrip("/"))})
        lines.append("  prompts " + " | ".join(prompts))
        markers = np.concatenate([g["obs/markers"][()] for g in demos])
        lines.append(
            f"  marker readings missing (NaN) {np.isnan(markers[:, 0]).mean() * 100:.1f}% of steps"
        )
    return "\n".join(lines)
