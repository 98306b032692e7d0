"""The wire protocol between the runtime and a robot driver.

Every message is a compact little-endian binary record behind an 8-byte header; the
byte-by-byte layout and the key expressions are documented in docs/protocol.md, which is
the reference for writing a driver in another language. No pickle, no JSON for the
high-rate streams.

Header (8 bytes): magic b"CV", version (u8), message type (u8), payload length (u32).
Decoding anything malformed (truncated, wrong magic, version, type or size, non-finite
numbers where they are not allowed) raises :class:`ProtocolError` and nothing else.
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

VERSION = 1
MAGIC = b"CV"
N_JOINTS = 7

# A command's time-to-live is honoured up to this long (s): a driver clamps a longer ttl
# to it, so that no single command can keep the arm moving once its sender falls silent.
MAX_TTL_S = 0.2

# JSON documents (a reset request's scene, a reset reply's scenario) are at most this
# many bytes and nest at most this deep; anything larger is refused before it is parsed.
MAX_DOCUMENT_BYTES = 65536
MAX_DOCUMENT_DEPTH = 16

_HEADER = struct.Struct("<2sBBI")
HEADER_SIZE = _HEADER.size  # 8


class ProtocolError(ValueError):
    """Bytes that are not a valid message of the expected kind."""


class MessageType(enum.IntEnum):
    JOINT_STATE = 1
    JOINT_VELOCITY_COMMAND = 2
    CAMERA_FRAME = 3
    DRIVER_STATUS = 4
    RESET_REQUEST = 5
    RESET_REPLY = 6
    ROBOT_INFO = 7
    SCENE_STATE = 8


class Encoding(enum.IntEnum):
    """Pixel encodings of a camera frame; the value is the wire code."""

    RGB8 = 1
    BGR8 = 2
    MONO8 = 3

    @property
    def channels(self) -> int:
        return 1 if self is Encoding.MONO8 else 3


class DriverMode(enum.IntEnum):
    IDLE = 0  # no command received since start or reset; holding still
    RUNNING = 1  # following fresh commands
    STOPPING = 2  # watchdog tripped, ramping to zero velocity under the jerk limits
    STOPPED = 3  # at rest after a watchdog stop; the next fresh command resumes
    FAULT = 4  # an error the driver cannot recover from by itself; see last_error


# ---------------------------------------------------------------- key expressions

_ROBOT_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass(frozen=True)
class Keys:
    """Zenoh key expressions for one robot, all under ``civil/<robot>/``."""

    robot: str = "franka"

    def __post_init__(self) -> None:
        if not _ROBOT_NAME.match(self.robot):
            raise ValueError(f"Keys.robot must match [A-Za-z0-9_-]{{1,64}}, got {self.robot!r}")

    @property
    def prefix(self) -> str:
        return f"civil/{self.robot}"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def command(self) -> str:
        return f"{self.prefix}/command"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def reset(self) -> str:
        return f"{self.prefix}/reset"

    @property
    def info(self) -> str:
        """Queryable answering :class:`RobotInfo`: the robot's model and the limits the
        driver enforces."""
        return f"{self.prefix}/info"

    @property
    def scene(self) -> str:
        """The scene's object poses (:class:`SceneState`): simulators only, for display."""
        return f"{self.prefix}/scene"

    @property
    def alive(self) -> str:
        """Liveliness token the driver holds while it runs."""
        return f"{self.prefix}/alive"

    def camera(self, name: str) -> str:
        if not _ROBOT_NAME.match(name):
            raise ValueError(f"camera name must match [A-Za-z0-9_-]{{1,64}}, got {name!r}")
        return f"{self.prefix}/camera/{name}"

    @property
    def cameras(self) -> str:
        """Wildcard matching every camera stream."""
        return f"{self.prefix}/camera/*"


# ---------------------------------------------------------------- framing helpers


def _frame(kind: MessageType, payload: bytes) -> bytes:
    return _HEADER.pack(MAGIC, VERSION, int(kind), len(payload)) + payload


def peek_type(data: bytes | memoryview) -> MessageType:
    """Check the header of ``data`` and return its message type."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError(f"message truncated: {len(data)} bytes, header needs {HEADER_SIZE}")
    magic, version, kind, length = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise ProtocolError(f"protocol version {version}, this side speaks {VERSION}")
    if length != len(data) - HEADER_SIZE:
        raise ProtocolError(
            f"payload length field says {length} bytes, message carries {len(data) - HEADER_SIZE}"
        )
    try:
        return MessageType(kind)
    except ValueError:
        raise ProtocolError(f"unknown message type {kind}") from None


def _payload(data: bytes, kind: MessageType) -> memoryview:
    got = peek_type(data)
    if got is not kind:
        raise ProtocolError(f"expected a {kind.name} message, got {got.name}")
    return memoryview(data)[HEADER_SIZE:]


def _fixed(payload: memoryview, layout: struct.Struct, kind: MessageType) -> tuple:
    if len(payload) != layout.size:
        raise ProtocolError(f"{kind.name} payload must be {layout.size} bytes, got {len(payload)}")
    return layout.unpack(payload)


def _finite(values: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(values)):
        raise ProtocolError(f"{what} contains NaN or inf")
    return values


def _text(raw: bytes | memoryview, what: str) -> str:
    try:
        return bytes(raw).decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} is not valid UTF-8") from None


def _vec(values: object, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.shape != (N_JOINTS,):
        raise ValueError(f"{what} must have {N_JOINTS} values, got {a.shape}")
    a.setflags(write=False)
    return a


def _depth(doc: Any) -> int:
    """How deep the arrays and objects of a parsed JSON document nest (iterative)."""
    deepest = 0
    todo = [(doc, 1)]
    while todo:
        node, depth = todo.pop()
        if isinstance(node, dict | list):
            deepest = max(deepest, depth)
            todo.extend((v, depth + 1) for v in (node.values() if isinstance(node, dict) else node))
    return deepest


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON allows")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:20]} is too large for a double")
    return value


def parse_document(text: str, what: str) -> Any:
    """Parse a JSON document of the protocol (a reset request's scene, a reset reply's
    scenario) within :data:`MAX_DOCUMENT_BYTES` and :data:`MAX_DOCUMENT_DEPTH`.

    Raises :class:`ProtocolError` naming ``what`` for anything else: too large, too deep,
    not JSON, NaN or infinity, an integer of more digits than Python parses.
    """
    size = len(text.encode("utf-8"))
    if size > MAX_DOCUMENT_BYTES:
        raise ProtocolError(f"{what} is {size} bytes, at most {MAX_DOCUMENT_BYTES} allowed")
    try:
        doc = json.loads(text, parse_constant=_no_constant, parse_float=_finite_float)
    except RecursionError:
        raise ProtocolError(f"{what} nests deeper than {MAX_DOCUMENT_DEPTH}") from None
    except ValueError as exc:
        raise ProtocolError(f"{what} is not valid JSON ({exc})") from None
    depth = _depth(doc)
    if depth > MAX_DOCUMENT_DEPTH:
        raise ProtocolError(f"{what} nests {depth} deep, at most {MAX_DOCUMENT_DEPTH}")
    return doc


# ---------------------------------------------------------------- messages


@dataclass(frozen=True, eq=False)
class JointState:
    """Measured arm state, published by the driver at 100 Hz or more."""

    seq: int
    time: float  # driver clock, s (see docs/protocol.md: steady, the same clock as frames)
    q: np.ndarray  # (7,) joint positions, rad
    dq: np.ndarray  # (7,) joint velocities, rad/s
    gripper_width: float  # distance between the fingers, m

    _LAYOUT: ClassVar[struct.Struct] = struct.Struct("<Qd7d7dd")
    KIND: ClassVar[MessageType] = MessageType.JOINT_STATE

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _vec(self.q, "JointState.q"))
        object.__setattr__(self, "dq", _vec(self.dq, "JointState.dq"))

    def encode(self) -> bytes:
        return _frame(
            self.KIND,
            self._LAYOUT.pack(self.seq, self.time, *self.q, *self.dq, self.gripper_width),
        )

    @classmethod
    def decode(cls, data: bytes) -> JointState:
        v = _fixed(_payload(data, cls.KIND), cls._LAYOUT, cls.KIND)
        q = _finite(np.array(v[2:9]), "JointState.q")
        dq = _finite(np.array(v[9:16]), "JointState.dq")
        if not (math.isfinite(v[1]) and math.isfinite(v[16])):
            raise ProtocolError("JointState time or gripper width is NaN or inf")
        return cls(seq=v[0], time=v[1], q=q, dq=dq, gripper_width=v[16])


@dataclass(frozen=True, eq=False)
class JointVelocityCommand:
    """Joint-velocity target for the arm, valid for ``ttl`` seconds after its receipt
    (at most :data:`MAX_TTL_S`: see :attr:`effective_ttl`).

    A driver that receives nothing newer before the time-to-live runs out ramps the arm
    to zero velocity under the jerk limits.
    """

    seq: int
    time: float  # sender clock when sent, s (Unix time)
    ttl: float  # time-to-live, s
    dq: np.ndarray  # (7,) joint velocities, rad/s
    gripper: float  # 0.0 = open, 1.0 = closed; the driver closes above 0.5

    _LAYOUT: ClassVar[struct.Struct] = struct.Struct("<Qdd7dd")
    KIND: ClassVar[MessageType] = MessageType.JOINT_VELOCITY_COMMAND

    def __post_init__(self) -> None:
        object.__setattr__(self, "dq", _vec(self.dq, "JointVelocityCommand.dq"))

    @property
    def effective_ttl(self) -> float:
        """The time-to-live a driver honours, s: ``ttl`` clamped to :data:`MAX_TTL_S`."""
        return min(self.ttl, MAX_TTL_S)

    def encode(self) -> bytes:
        return _frame(
            self.KIND, self._LAYOUT.pack(self.seq, self.time, self.ttl, *self.dq, self.gripper)
        )

    @classmethod
    def decode(cls, data: bytes) -> JointVelocityCommand:
        v = _fixed(_payload(data, cls.KIND), cls._LAYOUT, cls.KIND)
        dq = _finite(np.array(v[3:10]), "JointVelocityCommand.dq")
        if not all(math.isfinite(x) for x in (v[1], v[2], v[10])):
            raise ProtocolError("JointVelocityCommand time, ttl or gripper is NaN or inf")
        if v[2] <= 0.0:
            raise ProtocolError(f"JointVelocityCommand ttl must be positive, got {v[2]}")
        return cls(seq=v[0], time=v[1], ttl=v[2], dq=dq, gripper=v[10])


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One image from a named camera, row-major, height x width x channels."""

    seq: int
    capture_time: float  # driver clock when the image was taken, s
    camera: str
    encoding: Encoding
    pixels: np.ndarray  # (H, W, C) uint8, or (H, W) for mono8

    _LAYOUT: ClassVar[struct.Struct] = struct.Struct("<QdHHBB")
    KIND: ClassVar[MessageType] = MessageType.CAMERA_FRAME

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])

    def encode(self) -> bytes:
        name = self.camera.encode("utf-8")
        if not 0 < len(name) < 256:
            raise ValueError(f"camera name must be 1..255 bytes, got {len(name)}")
        pixels = np.ascontiguousarray(self.pixels, dtype=np.uint8)
        expected = (self.height, self.width) + (
            (self.encoding.channels,) if self.encoding.channels > 1 else ()
        )
        if pixels.shape != expected:
            raise ValueError(f"pixels shape {pixels.shape} does not fit {self.encoding.name}")
        head = self._LAYOUT.pack(
            self.seq, self.capture_time, self.width, self.height, int(self.encoding), len(name)
        )
        return _frame(self.KIND, head + name + pixels.tobytes())

    @classmethod
    def decode(cls, data: bytes) -> CameraFrame:
        payload = _payload(data, cls.KIND)
        if len(payload) < cls._LAYOUT.size:
            raise ProtocolError(f"CAMERA_FRAME payload truncated: {len(payload)} bytes")
        seq, t, width, height, code, name_len = cls._LAYOUT.unpack_from(payload)
        try:
            encoding = Encoding(code)
        except ValueError:
            raise ProtocolError(f"unknown pixel encoding {code}") from None
        if not math.isfinite(t):
            raise ProtocolError("CAMERA_FRAME capture time is NaN or inf")
        if name_len == 0:
            raise ProtocolError("CAMERA_FRAME camera name is empty")
        start = cls._LAYOUT.size + name_len
        n_pixels = width * height * encoding.channels
        if len(payload) != start + n_pixels:
            raise ProtocolError(
                f"CAMERA_FRAME of {width}x{height} {encoding.name} needs {n_pixels} pixel bytes, "
                f"got {len(payload) - start}"
            )
        if width == 0 or height == 0:
            raise ProtocolError(f"CAMERA_FRAME has an empty image ({width}x{height})")
        name = _text(payload[cls._LAYOUT.size : start], "camera name")
        shape = (height, width) + ((encoding.channels,) if encoding.channels > 1 else ())
        pixels = np.frombuffer(payload[start:], dtype=np.uint8).reshape(shape)
        return cls(seq=seq, capture_time=t, camera=name, encoding=encoding, pixels=pixels)


@dataclass(frozen=True)
class DriverStatus:
    """The driver's state of mind, published when it changes and at least at 10 Hz."""

    seq: int
    time: float  # driver clock, s
    mode: DriverMode
    watchdog_tripped: bool  # the last stop was the command watchdog's
    success: bool  # the loaded scene's task is solved (False where the scene has no task)
    episode: int  # number of resets answered since the driver started
    last_error: str = ""

    _LAYOUT: ClassVar[struct.Struct] = struct.Struct("<QdBBBxIH")
    KIND: ClassVar[MessageType] = MessageType.DRIVER_STATUS

    def encode(self) -> bytes:
        err = self.last_error.encode("utf-8")[:65535]
        head = self._LAYOUT.pack(
            self.seq,
            self.time,
            int(self.mode),
            int(self.watchdog_tripped),
            int(self.success),
            self.episode,
            len(err),
        )
        return _frame(self.KIND, head + err)

    @classmethod
    def decode(cls, data: bytes) -> DriverStatus:
        payload = _payload(data, cls.KIND)
        if len(payload) < cls._LAYOUT.size:
            raise ProtocolError(f"DRIVER_STATUS payload truncated: {len(payload)} bytes")
        seq, t, mode, tripped, success, episode, err_len = cls._LAYOUT.unpack_from(payload)
        if len(payload) != cls._LAYOUT.size + err_len:
            raise ProtocolError(
                f"DRIVER_STATUS error text is {len(payload) - cls._LAYOUT.size} bytes, "
                f"length field says {err_len}"
            )
        try:
            mode = DriverMode(mode)
        except ValueError:
            raise ProtocolError(f"unknown driver mode {mode}") from None
        if tripped > 1 or success > 1:
            raise ProtocolError("DRIVER_STATUS flags must be 0 or 1")
        if not math.isfinite(t):
            raise ProtocolError("DRIVER_STATUS time is NaN or inf")
        return cls(
            seq=seq,
            time=t,
            mode=mode,
            watchdog_tripped=bool(tripped),
            success=bool(success),
            episode=episode,
            last_error=_text(payload[cls._LAYOUT.size :], "last_error"),
        )


@dataclass(frozen=True)
class ResetRequest:
    """Query payload for ``civil/<robot>/reset``: put the arm at home and load a scene.

    ``scene`` is a JSON document (UTF-8) that the driver understands; an empty string
    asks for the driver's default scene.
    """

    seq: int
    scene: str = ""

    _LAYOUT: ClassVar[struct.Struct] = struct.Struct("<Q")
    KIND: ClassVar[MessageType] = MessageType.RESET_REQUEST

    def encode(self) -> bytes:
        return _frame(self.KIND, self._LAYOUT.pack(self.seq) + self.scene.encode("utf-8"))

    @classmethod
    def decode(cls, data: bytes) -> ResetRequest:
        payload = _payload(data, cls.KIND)
        if len(payload) < cls._LAYOUT.size:
            raise ProtocolError(f"RESET_REQUEST payload truncated: {len(payload)} bytes")
        (seq,) = cls._LAYOUT.unpack_from(payload)
        return cls(seq=seq, scene=_text(payload[cls._LAYOUT.size :], "scene"))


@dataclass(frozen=True)
class ResetReply:
    """Reply to a reset query: whether the scene was loaded, and the new episode number."""

    seq: int  # the request's seq
    ok: bool
    episode: int
    message: str = ""

    _LAYOUT: ClassVar[struct.Struct] = struct.Struct("<QBxxxI")
    KIND: ClassVar[MessageType] = MessageType.RESET_REPLY

    def encode(self) -> bytes:
        head = self._LAYOUT.pack(self.seq, int(self.ok), self.episode)
        return _frame(self.KIND, head + self.message.encode("utf-8"))

    @classmethod
    def decode(cls, data: bytes) -> ResetReply:
        payload = _payload(data, cls.KIND)
        if len(payload) < cls._LAYOUT.size:
            raise ProtocolError(f"RESET_REPLY payload truncated: {len(payload)} bytes")
        seq, ok, episode = cls._LAYOUT.unpack_from(payload)
        if ok > 1:
            raise ProtocolError("RESET_REPLY ok flag must be 0 or 1")
        return cls(
            seq=seq,
            ok=bool(ok),
            episode=episode,
            message=_text(payload[cls._LAYOUT.size :], "message"),
        )


MAX_INFO_JOINTS = 64  # joints one ROBOT_INFO may describe


def _limit_vec(values: object, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RobotInfo:
    """What a driver's robot is and the limits it enforces (the reply of the
    ``civil/<robot>/info`` queryable).

    The limits are the driver's own: its robot's published joint limits, the velocity
    limits already scaled by any speed fraction the driver was started with. A client
    plans within the stricter of these and its own (:func:`civil.runtime.limits.limits_for_robot`).
    """

    model: str  # e.g. "fr3", "panda"
    q_min: np.ndarray  # (J,) rad
    q_max: np.ndarray  # (J,) rad
    dq_max: np.ndarray  # (J,) rad/s
    ddq_max: np.ndarray  # (J,) rad/s^2
    dddq_max: np.ndarray  # (J,) rad/s^3

    _HEAD: ClassVar[struct.Struct] = struct.Struct("<HBx")
    KIND: ClassVar[MessageType] = MessageType.ROBOT_INFO
    _FIELDS: ClassVar[tuple[str, ...]] = ("q_min", "q_max", "dq_max", "ddq_max", "dddq_max")

    def __post_init__(self) -> None:
        for name in self._FIELDS:
            object.__setattr__(self, name, _limit_vec(getattr(self, name), f"RobotInfo.{name}"))
        problem = _info_problem(
            self.model.encode("utf-8"), [getattr(self, f) for f in self._FIELDS]
        )
        if problem:
            raise ValueError(f"RobotInfo: {problem}")

    @property
    def n_joints(self) -> int:
        return int(self.q_min.shape[0])

    def encode(self) -> bytes:
        name = self.model.encode("utf-8")
        head = self._HEAD.pack(self.n_joints, len(name))
        body = np.concatenate([getattr(self, f) for f in self._FIELDS]).astype("<f8").tobytes()
        return _frame(self.KIND, head + name + body)

    @classmethod
    def decode(cls, data: bytes) -> RobotInfo:
        payload = _payload(data, cls.KIND)
        if len(payload) < cls._HEAD.size:
            raise ProtocolError(f"ROBOT_INFO payload truncated: {len(payload)} bytes")
        n, name_len = cls._HEAD.unpack_from(payload)
        if not 0 < n <= MAX_INFO_JOINTS:
            raise ProtocolError(f"ROBOT_INFO joint count must be 1..{MAX_INFO_JOINTS}, got {n}")
        start = cls._HEAD.size + name_len
        expected = start + 5 * 8 * n
        if len(payload) != expected:
            raise ProtocolError(
                f"ROBOT_INFO of {n} joints with a {name_len}-byte model name needs "
                f"{expected} payload bytes, got {len(payload)}"
            )
        name = bytes(payload[cls._HEAD.size : start])
        values = np.frombuffer(payload[start:], dtype="<f8").astype(np.float64).reshape(5, n)
        problem = _info_problem(name, list(values))
        if problem:
            raise ProtocolError(f"ROBOT_INFO {problem}")
        return cls(_text(name, "model name"), *values)


def _info_problem(name: bytes, arrays: list[np.ndarray]) -> str:
    """Why these fields make no valid ROBOT_INFO ('' when they do)."""
    if not 0 < len(name) < 256:
        return f"model name must be 1..255 bytes, got {len(name)}"
    n = arrays[0].shape[0]
    if not 0 < n <= MAX_INFO_JOINTS or any(a.shape != (n,) for a in arrays):
        return f"limits must be 1..{MAX_INFO_JOINTS} values each, the same count for all"
    if not all(np.all(np.isfinite(a)) for a in arrays):
        return "limits contain NaN or inf"
    q_min, q_max, *rates = arrays
    if not np.all(q_min < q_max):
        return "q_min must be below q_max on every joint"
    if not all(np.all(a > 0) for a in rates):
        return "velocity, acceleration and jerk limits must be positive"
    return ""


MAX_SCENE_STATE_OBJECTS = 64  # objects one SCENE_STATE may carry (a reset's scene's bound)
MAX_OBJECT_NAME_BYTES = 64  # an object's name in a SCENE_STATE, UTF-8
QUATERNION_NORM_TOLERANCE = 1e-3  # how far from 1 an orientation's norm may be


@dataclass(frozen=True)
class ObjectPose:
    """Where one object of the scene is: position (m) and orientation (unit quaternion,
    x y z w) in the robot's base frame."""

    name: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", tuple(map(float, self.position)))
        object.__setattr__(self, "orientation", tuple(map(float, self.orientation)))
        problem = _pose_problem(self.name, self.position, self.orientation)
        if problem:
            raise ValueError(f"ObjectPose: {problem}")


@dataclass(frozen=True)
class SceneState:
    """The poses of a simulated scene's objects (published by simulators only, at a
    modest rate; a real driver has none). For display: a client never acts on them."""

    seq: int
    time: float  # driver clock, s (the clock of JointState.time)
    episode: int  # resets served when the poses were read (DriverStatus.episode)
    objects: tuple[ObjectPose, ...] = ()

    _HEAD: ClassVar[struct.Struct] = struct.Struct("<QdIHxx")
    _POSE: ClassVar[struct.Struct] = struct.Struct("<7d")
    KIND: ClassVar[MessageType] = MessageType.SCENE_STATE

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        if len(self.objects) > MAX_SCENE_STATE_OBJECTS:
            raise ValueError(
                f"SceneState.objects: at most {MAX_SCENE_STATE_OBJECTS}, got {len(self.objects)}"
            )
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"SceneState.objects: names must differ, got {names}")
        if not math.isfinite(self.time):
            raise ValueError(f"SceneState.time must be finite, got {self.time}")

    def encode(self) -> bytes:
        parts = [self._HEAD.pack(self.seq, self.time, self.episode, len(self.objects))]
        for o in self.objects:
            name = o.name.encode("utf-8")
            parts += [bytes([len(name)]), name, self._POSE.pack(*o.position, *o.orientation)]
        return _frame(self.KIND, b"".join(parts))

    @classmethod
    def decode(cls, data: bytes) -> SceneState:
        payload = _payload(data, cls.KIND)
        if len(payload) < cls._HEAD.size:
            raise ProtocolError(f"SCENE_STATE payload truncated: {len(payload)} bytes")
        seq, t, episode, n = cls._HEAD.unpack_from(payload)
        if not math.isfinite(t):
            raise ProtocolError("SCENE_STATE time is NaN or inf")
        if n > MAX_SCENE_STATE_OBJECTS:
            raise ProtocolError(
                f"SCENE_STATE carries at most {MAX_SCENE_STATE_OBJECTS} objects, says {n}"
            )
        objects: list[ObjectPose] = []
        at = cls._HEAD.size
        for i in range(n):
            if at >= len(payload):
                raise ProtocolError(f"SCENE_STATE truncated: {n} objects said, {i} present")
            m = payload[at]
            end = at + 1 + m + cls._POSE.size
            if end > len(payload):
                raise ProtocolError(f"SCENE_STATE truncated in object {i}")
            name = _text(payload[at + 1 : at + 1 + m], f"SCENE_STATE object {i}'s name")
            values = cls._POSE.unpack_from(payload, at + 1 + m)
            problem = _pose_problem(name, values[:3], values[3:])
            if problem:
                raise ProtocolError(f"SCENE_STATE object {i}: {problem}")
            objects.append(ObjectPose(name, values[:3], values[3:]))
            at = end
        if at != len(payload):
            raise ProtocolError(
                f"SCENE_STATE of {n} objects ends at byte {at}, payload has {len(payload)}"
            )
        if len({o.name for o in objects}) != n:
            raise ProtocolError("SCENE_STATE names an object twice")
        return cls(seq=seq, time=t, episode=episode, objects=tuple(objects))


def object_name_problem(name: str) -> str:
    """Why a SCENE_STATE cannot carry this object name ('' when it can)."""
    if not isinstance(name, str):
        return f"name must be a string, got {type(name).__name__}"
    size = len(name.encode("utf-8"))
    if not 0 < size <= MAX_OBJECT_NAME_BYTES:
        return f"name must be 1..{MAX_OBJECT_NAME_BYTES} bytes of UTF-8, got {size}"
    if not name.isprintable():
        return f"name {name!r} holds a character that does not print"
    return ""


def _pose_problem(name: str, position: tuple, orientation: tuple) -> str:
    """Why these fields make no valid object pose ('' when they do)."""
    problem = object_name_problem(name)
    if problem:
        return problem
    if len(position) != 3 or len(orientation) != 4:
        return "position needs 3 numbers and orientation 4"
    if not all(map(math.isfinite, (*position, *orientation))):
        return f"pose of {name!r} contains NaN or inf"
    norm = math.hypot(*orientation)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return f"orientation of {name!r} is no unit quaternion (norm {norm:.6g})"
    return ""


Message = (
    JointState
    | JointVelocityCommand
    | CameraFrame
    | DriverStatus
    | ResetRequest
    | ResetReply
    | RobotInfo
    | SceneState
)

_DECODERS: dict[MessageType, type] = {
    m.KIND: m
    for m in (
        JointState,
        JointVelocityCommand,
        CameraFrame,
        DriverStatus,
        ResetRequest,
        ResetReply,
        RobotInfo,
        SceneState,
    )
}


def decode(data: bytes) -> Message:
    """Decode any message by the type in its header."""
    kind = peek_type(data)
    return _DECODERS[kind].decode(data)


@dataclass
class DecodeCounter:
    """Counts what a subscriber received and what it dropped as malformed."""

    received: int = 0
    dropped: int = 0
    last_error: str = field(default="")
