"""Wire protocol: round trips, and malformed bytes only ever raise ProtocolError."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from civil.runtime import protocol as P

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec7 = st.lists(finite, min_size=7, max_size=7).map(np.array)
seq = st.integers(min_value=0, max_value=2**64 - 1)
u32 = st.integers(min_value=0, max_value=2**32 - 1)
text = st.text(max_size=200)


@st.composite
def frames(draw: st.DrawFn) -> P.CameraFrame:
    enc = draw(st.sampled_from(list(P.Encoding)))
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    shape = (h, w) if enc is P.Encoding.MONO8 else (h, w, 3)
    pixels = np.frombuffer(
        draw(st.binary(min_size=int(np.prod(shape)), max_size=int(np.prod(shape)))), np.uint8
    ).reshape(shape)
    name = draw(st.text(min_size=1, max_size=20).filter(lambda s: 0 < len(s.encode()) < 256))
    return P.CameraFrame(
        seq=draw(seq), capture_time=draw(finite), camera=name, encoding=enc, pixels=pixels
    )


states = st.builds(P.JointState, seq=seq, time=finite, q=vec7, dq=vec7, gripper_width=finite)
commands = st.builds(
    P.JointVelocityCommand,
    seq=seq,
    time=finite,
    ttl=st.floats(min_value=1e-6, max_value=1e6),
    dq=vec7,
    gripper=finite,
)
statuses = st.builds(
    P.DriverStatus,
    seq=seq,
    time=finite,
    mode=st.sampled_from(list(P.DriverMode)),
    watchdog_tripped=st.booleans(),
    success=st.booleans(),
    episode=u32,
    last_error=text,
)
resets = st.builds(P.ResetRequest, seq=seq, scene=text)
replies = st.builds(P.ResetReply, seq=seq, ok=st.booleans(), episode=u32, message=text)


@st.composite
def infos(draw: st.DrawFn) -> P.RobotInfo:
    n = draw(st.integers(1, 9))
    bound = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
    lo = np.array(draw(st.lists(bound, min_size=n, max_size=n)))
    span = np.array(draw(st.lists(st.floats(1e-3, 10.0), min_size=n, max_size=n)))
    rates = [
        np.array(draw(st.lists(st.floats(1e-6, 1e6), min_size=n, max_size=n))) for _ in range(3)
    ]
    model = draw(st.text(min_size=1, max_size=20).filter(lambda s: 0 < len(s.encode()) < 256))
    return P.RobotInfo(model, lo, lo + span, *rates)


@st.composite
def scene_states(draw: st.DrawFn) -> P.SceneState:
    n = draw(st.integers(0, 6))
    names = draw(
        st.lists(
            st.text(min_size=1, max_size=20).filter(
                lambda s: s.isprintable() and len(s.encode()) <= P.MAX_OBJECT_NAME_BYTES
            ),
            min_size=n,
            max_size=n,
            unique=True,
        )
    )
    objects = []
    for name in names:
        q = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
        q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-3 else np.array([0.0, 0, 0, 1])
        position = draw(st.lists(finite, min_size=3, max_size=3))
        objects.append(P.ObjectPose(name, position, q))
    return P.SceneState(seq=draw(seq), time=draw(finite), episode=draw(u32), objects=objects)


messages = st.one_of(states, commands, frames(), statuses, resets, replies, infos(), scene_states())


def same(a: P.Message, b: P.Message) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


@given(messages)
def test_every_message_round_trips(msg: P.Message) -> None:
    data = msg.encode()
    assert same(type(msg).decode(data), msg)
    assert same(P.decode(data), msg)


def test_fixed_sizes_match_the_documented_layout() -> None:
    s = P.JointState(seq=1, time=2.0, q=np.zeros(7), dq=np.ones(7), gripper_width=0.08)
    c = P.JointVelocityCommand(seq=1, time=2.0, ttl=0.1, dq=np.zeros(7), gripper=0.0)
    assert len(s.encode()) == 8 + 136
    assert len(c.encode()) == 8 + 88
    f = P.CameraFrame(
        seq=1,
        capture_time=0.0,
        camera="static",
        encoding=P.Encoding.RGB8,
        pixels=np.zeros((200, 200, 3), np.uint8),
    )
    assert len(f.encode()) == 8 + 22 + len("static") + 200 * 200 * 3
    st_ = P.DriverStatus(
        seq=1,
        time=0.0,
        mode=P.DriverMode.IDLE,
        watchdog_tripped=False,
        success=False,
        episode=0,
        last_error="ab",
    )
    assert len(st_.encode()) == 8 + 26 + 2
    assert len(P.ResetReply(seq=1, ok=True, episode=3, message="").encode()) == 8 + 16
    assert len(P.ResetRequest(seq=1, scene="{}").encode()) == 8 + 8 + 2
    header = s.encode()[:8]
    assert struct.unpack("<2sBBI", header) == (b"CV", P.VERSION, 1, 136)


def _state_bytes() -> bytes:
    return P.JointState(
        seq=7, time=1.5, q=np.arange(7.0), dq=np.zeros(7), gripper_width=0.04
    ).encode()


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: b[:5], "truncated"),
        (lambda b: b[:-1], "payload length"),
        (lambda b: b + b"\0", "payload length"),
        (lambda b: b[:2] + bytes([P.VERSION + 1]) + b[3:], "version"),
        (lambda b: b"XX" + b[2:], "magic"),
        (lambda b: b[:3] + bytes([99]) + b[4:], "unknown message type"),
    ],
)
def test_malformed_state_raises_named_error(mutate, message: str) -> None:
    with pytest.raises(P.ProtocolError, match=message):
        P.JointState.decode(mutate(_state_bytes()))


def test_wrong_kind_is_refused() -> None:
    with pytest.raises(P.ProtocolError, match="expected a JOINT_VELOCITY_COMMAND"):
        P.JointVelocityCommand.decode(_state_bytes())


def test_non_finite_command_is_refused() -> None:
    good = P.JointVelocityCommand(seq=1, time=0.0, ttl=0.1, dq=np.zeros(7), gripper=0.0).encode()
    bad = good[: 8 + 24] + struct.pack("<d", float("nan")) + good[8 + 32 :]
    with pytest.raises(P.ProtocolError, match="NaN"):
        P.JointVelocityCommand.decode(bad)
    zero_ttl = good[: 8 + 16] + struct.pack("<d", 0.0) + good[8 + 24 :]
    with pytest.raises(P.ProtocolError, match="ttl"):
        P.JointVelocityCommand.decode(zero_ttl)


def test_frame_with_wrong_pixel_count_is_refused() -> None:
    f = P.CameraFrame(
        seq=1,
        capture_time=0.0,
        camera="ego",
        encoding=P.Encoding.RGB8,
        pixels=np.zeros((4, 4, 3), np.uint8),
    ).encode()
    short = f[:-3]
    short = short[:4] + struct.pack("<I", len(short) - 8) + short[8:]
    with pytest.raises(P.ProtocolError, match="pixel bytes"):
        P.CameraFrame.decode(short)


@settings(max_examples=500)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_a_decoder(data: bytes) -> None:
    for decoder in (
        P.decode,
        P.JointState.decode,
        P.JointVelocityCommand.decode,
        P.CameraFrame.decode,
        P.DriverStatus.decode,
        P.RobotInfo.decode,
        P.SceneState.decode,
    ):
        with contextlib.suppress(P.ProtocolError):
            decoder(data)


@settings(max_examples=500)
@given(messages, st.data())
def test_mutated_messages_never_crash_a_decoder(msg: P.Message, data: st.DataObject) -> None:
    raw = bytearray(msg.encode())
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        if op == "flip" and raw:
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "cut" and raw:
            raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
        else:
            i = data.draw(st.integers(0, len(raw)))
            raw[i:i] = data.draw(st.binary(min_size=1, max_size=8))
    try:
        out = type(msg).decode(bytes(raw))
    except P.ProtocolError:
        return
    assert type(out) is type(msg)


def test_keys_live_under_the_robot_namespace() -> None:
    k = P.Keys("panda1")
    assert (k.state, k.command, k.status, k.reset) == (
        "civil/panda1/state",
        "civil/panda1/command",
        "civil/panda1/status",
        "civil/panda1/reset",
    )
    assert k.camera("static") == "civil/panda1/camera/static"
    assert k.scene == "civil/panda1/scene"
    with pytest.raises(ValueError, match="robot"):
        P.Keys("a/b")


@settings(max_examples=500)
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300).map(lambda b: b.decode("latin-1"))))
def test_random_documents_never_crash_the_document_parser(text: str) -> None:
    """The reset documents' parser (a request's scene, a reply's scenario) raises only
    ProtocolError, and what it returns is within the documented depth."""
    try:
        doc = P.parse_document(text, "document")
    except P.ProtocolError:
        return
    assert P._depth(doc) <= P.MAX_DOCUMENT_DEPTH


def test_oversized_or_deep_documents_are_refused() -> None:
    with pytest.raises(P.ProtocolError, match="bytes"):
        P.parse_document(" " * (P.MAX_DOCUMENT_BYTES + 1), "scene")
    with pytest.raises(P.ProtocolError, match="nests"):
        P.parse_document("[" * 17 + "]" * 17, "scene")
    with pytest.raises(P.ProtocolError, match="nests"):
        P.parse_document("[" * 50_000, "scene")
    with pytest.raises(P.ProtocolError, match="not valid JSON"):
        P.parse_document('{"x": NaN}', "scene")
    assert P.parse_document("[" * 16 + "]" * 16, "scene") is not None


def test_robot_info_layout_and_refusals() -> None:
    """ROBOT_INFO is 4 + m + 40 J payload bytes; impossible limits never decode."""
    from civil.runtime.limits import FR3, robot_info_from_limits

    info = robot_info_from_limits("fr3", FR3)
    data = info.encode()
    assert len(data) == 8 + 4 + 3 + 40 * 7
    assert struct.unpack_from("<2sBBIHB", data) == (b"CV", P.VERSION, 7, 4 + 3 + 280, 7, 3)
    assert np.array_equal(np.frombuffer(data[15 : 15 + 56], "<f8"), FR3.q_min)
    body = 15 + 56 * 2  # dq_max of joint 1
    for value, message in ((float("nan"), "NaN"), (0.0, "positive"), (-1.0, "positive")):
        bad = data[:body] + struct.pack("<d", value) + data[body + 8 :]
        with pytest.raises(P.ProtocolError, match=message):
            P.RobotInfo.decode(bad)
    swapped = data[:15] + data[15 + 56 : 15 + 112] + data[15 : 15 + 56] + data[15 + 112 :]
    with pytest.raises(P.ProtocolError, match="q_min"):
        P.RobotInfo.decode(swapped)
    zero_joints = data[:8] + struct.pack("<HB", 0, 3) + data[11:]
    with pytest.raises(P.ProtocolError, match="joint count"):
        P.RobotInfo.decode(zero_joints)
    with pytest.raises(ValueError, match="q_min"):
        P.RobotInfo("x", [1.0], [0.0], [1.0], [1.0], [1.0])
    assert P.Keys("arm").info == "civil/arm/info"


def _scene_bytes() -> bytes:
    return P.SceneState(
        seq=3,
        time=2.5,
        episode=4,
        objects=[
            P.ObjectPose("red block", (0.5, 0.1, 0.2), (0.0, 0.0, 0.0, 1.0)),
            P.ObjectPose("ball", (0.4, -0.1, 0.025), (0.0, 0.0, 0.6, 0.8)),
        ],
    ).encode()


def _with_payload(data: bytes, payload: bytes) -> bytes:
    return data[:4] + struct.pack("<I", len(payload)) + payload


def test_scene_state_layout() -> None:
    """SCENE_STATE: a 24-byte head (seq, time, episode, N), then per object its name's
    length, the name, position xyz and quaternion xyzw."""
    data = _scene_bytes()
    assert len(data) == 8 + 24 + (1 + 9 + 56) + (1 + 4 + 56)
    assert struct.unpack_from("<2sBBIQdIH", data) == (
        b"CV",
        P.VERSION,
        8,
        len(data) - 8,
        3,
        2.5,
        4,
        2,
    )
    assert data[32] == 9 and data[33:42] == b"red block"
    assert struct.unpack_from("<7d", data, 42) == (0.5, 0.1, 0.2, 0.0, 0.0, 0.0, 1.0)
    empty = P.SceneState(seq=1, time=0.0, episode=0).encode()
    assert len(empty) == 8 + 24 and P.SceneState.decode(empty).objects == ()
    state = P.decode(data)
    assert isinstance(state, P.SceneState)
    assert state.objects[1] == P.ObjectPose("ball", (0.4, -0.1, 0.025), (0.0, 0.0, 0.6, 0.8))


def _pose_at(data: bytes, value: float, index: int) -> bytes:
    """The first object's pose number ``index`` (0..6: x y z qx qy qz qw) set to ``value``."""
    at = 8 + 24 + 1 + 9 + 8 * index
    return data[:at] + struct.pack("<d", value) + data[at + 8 :]


def _first_name(data: bytes, name: bytes) -> bytes:
    payload = data[8:32] + bytes([len(name)]) + name + data[8 + 24 + 1 + 9 :]
    return _with_payload(data, payload)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda b: _with_payload(b, b[8:20]), "truncated"),
        (lambda b: _with_payload(b, b[8:-1]), "truncated in object 1"),
        (lambda b: _with_payload(b, b[8 : 8 + 24 + 66]), "2 objects said, 1 present"),
        (lambda b: _with_payload(b, b[8:] + b"\0"), "ends at byte"),
        (lambda b: b[:28] + struct.pack("<H", 65) + b[30:], "at most 64 objects"),
        (lambda b: b[:16] + struct.pack("<d", float("inf")) + b[24:], "time is NaN"),
        (lambda b: _pose_at(b, float("nan"), 2), "NaN or inf"),
        (lambda b: _pose_at(b, float("inf"), 6), "NaN or inf"),
        (lambda b: _pose_at(b, 0.0, 6), "no unit quaternion"),
        (lambda b: _pose_at(b, 2.0, 6), "no unit quaternion"),
        (lambda b: _first_name(b, b""), r"1\.\.64 bytes"),
        (lambda b: _first_name(b, b"x" * 65), r"1\.\.64 bytes"),
        (lambda b: _first_name(b, b"\xff\xfe"), "not valid UTF-8"),
        (lambda b: _first_name(b, b"a\nb"), "does not print"),
        (lambda b: _first_name(b, b"ball"), "names an object twice"),
        (lambda b: b[:3] + bytes([P.MessageType.ROBOT_INFO]) + b[4:], "ROBOT_INFO"),
    ],
)
def test_malformed_scene_states_raise_named_errors(mutate, message: str) -> None:
    with pytest.raises(P.ProtocolError, match=message):
        P.SceneState.decode(mutate(_scene_bytes()))


def test_a_scene_state_that_cannot_be_sent_is_refused_when_built() -> None:
    pose = P.ObjectPose("a", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match=r"1\.\.64 bytes"):
        P.ObjectPose("", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="NaN"):
        P.ObjectPose("a", (float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="unit quaternion"):
        P.ObjectPose("a", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="position needs 3"):
        P.ObjectPose("a", (0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="names must differ"):
        P.SceneState(seq=1, time=0.0, episode=0, objects=[pose, pose])
    many = [P.ObjectPose(f"o{i}", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) for i in range(65)]
    with pytest.raises(ValueError, match="at most 64"):
        P.SceneState(seq=1, time=0.0, episode=0, objects=many)
    assert len(P.SceneState(seq=1, time=0.0, episode=0, objects=many[:64]).encode()) == (
        8 + 24 + sum(1 + len(f"o{i}") + 56 for i in range(64))
    )
