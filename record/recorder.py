"""The recording session: episodes of a person's demonstrations through the protocol.

Once per control step (the dataset's frame rate, the camera rate: 10 Hz) the recorder
takes the newest pair of camera frames, the joint state nearest their capture time and,
from the simulator, the pose snapshot they were rendered from; it asks the teleop device
for its twist, turns it into joint velocities (resolved rates, ``kinematics.py``) and
sets them as the target of the same :class:`ArmController` ``civil-run`` streams
through (Ruckig at 250 Hz under the Franka limits, every command with its ttl). The
step's action u is that target and the gripper command, as ``civil-collect`` records the
expert's: the joint velocities (rad/s) the arm follows for the next control period.
Kinesthetic teaching (``kinesthetic``) sends no command at all: u is the measured mean
joint velocity over the next period, (q[t+1] - q[t]) / dt, the gripper command whether
the fingers close.

Episodes start, stop and are saved or discarded by key (:class:`Key`). When the teleop
device goes silent for ``teleop_timeout_s`` the controller ramps the arm to rest by
itself (``stale_action``); so it does on any other controller fault and when an episode
reaches ``max_seconds``. The episode then waits, halted, to be saved or discarded.

A saved episode is annotated as ``civil-collect`` annotates its own (markers, boxes,
masks: ``civil.sim_robot.collect.Annotator``, from the simulator's ground truth,
``sim_truth.py``) and written with ``DatasetWriter.add``: durable at once, and the file
a readable dataset whatever kills the recorder afterwards.

A real scene (``calibration`` given: ``--markers aruco``) has no ground truth: the frames
come from the driver's camera streams or from OpenCV devices and files
(``civil.runtime.cameras``), each paired with the joint state received nearest to it, and
a saved episode is annotated from the ArUco marker cubes the cameras see
(``aruco_scene.py``). The prompt is then the person's (``prompt``, or asked before each
episode with ``ask_prompt``): a real scene has no scenario to take one from.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import zenoh

from civil.dataset.format import Dataset, DatasetLock, DatasetMeta, DatasetWriter, Episode
from civil.record.aruco_scene import ArucoAnnotator
from civil.record.calibration import Calibration
from civil.record.kinematics import resolved_rates
from civil.record.sim_truth import SimMirror, Truth, truth_key
from civil.record.teleop import Key, Teleop, TeleopInput
from civil.runtime.app import RESET_REPLY_S, RunError, scenario_of
from civil.runtime.cameras import Camera, CameraError, OpenCVCamera, ZenohCamera
from civil.runtime.controller import ArmController, ControllerConfig
from civil.runtime.limits import FRANKA, N_JOINTS, LimitsError, limits_for_robot, query_robot_info
from civil.runtime.protocol import (
    CameraFrame,
    DriverStatus,
    JointState,
    Keys,
    ProtocolError,
    ResetReply,
    ResetRequest,
    SceneState,
)
from civil.runtime.telemetry import (
    EpisodeReset,
    Event,
    Telemetry,
    TelemetrySettings,
    Tick,
)
from civil.runtime.transport import Latest, ZenohSettings, open_client_session

log = logging.getLogger(__name__)

CAMERAS = ("static", "ego")
FRAME_TIMEOUT_S = 2.0  # no frame this long: the driver is gone
GRIPPER_CLOSING_M = 0.001  # kinesthetic: the fingers closing (m per control period)
GRIPPER_CLOSED_BELOW_M = 0.075  # kinesthetic: closed at the start below this width (open 0.08)
CAMERA_WAIT_S = 5.0  # a camera with no frame this long after start-up is missing
STATE_WAIT_S = 30.0  # a driver with no joint state this long after start-up is missing


class RecordError(RuntimeError):
    """The session cannot go on (driver lost, no ground truth, refused reset)."""


@dataclass(frozen=True)
class RecordConfig:
    task: str
    out: Path
    robot: str = "franka"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    append: bool = False
    prompt: str | None = None  # None: the scenario's own prompts
    kinesthetic: bool = False  # --teleop none: the person moves the arm, nothing is commanded
    teleop_name: str = "keyboard"  # recorded in each episode's attributes
    split: str = "train"  # the simulator's scenarios, from seed ``seed`` on
    seed: int = 0
    control_hz: float = 10.0
    max_seconds: float = 60.0  # an episode halts (the arm stopped) after this long
    teleop_timeout_s: float = 0.5  # a teleop silent this long stops the arm
    # A real scene: markers from ArUco cubes (None: the simulator's ground truth).
    calibration: Calibration | None = None
    cameras: tuple[tuple[str, int | str], ...] = ()  # OpenCV sources; else the driver's streams
    ask_prompt: bool = False  # ask the person for the prompt before each episode
    # The live view: the cameras, the arm in 3D, the teleop's command, the session's lines
    # as events (``--rerun``; civil-run's telemetry).
    rerun: TelemetrySettings = field(default_factory=TelemetrySettings)

    def __post_init__(self) -> None:
        if not self.control_hz > 0:
            raise ValueError(f"RecordConfig.control_hz must be positive, got {self.control_hz}")
        if not self.max_seconds > 0:
            raise ValueError(f"RecordConfig.max_seconds must be positive, got {self.max_seconds}")
        if not 2.0 / self.control_hz <= self.teleop_timeout_s <= 5.0:
            raise ValueError(
                "RecordConfig.teleop_timeout_s must span two control periods and at most 5 s, "
                f"got {self.teleop_timeout_s}"
            )
        if self.prompt is not None and not self.prompt.strip():
            raise ValueError("RecordConfig.prompt must not be empty")
        if self.seed < 0:
            raise ValueError(f"RecordConfig.seed must be >= 0, got {self.seed}")
        names = [name for name, _ in self.cameras]
        unknown = sorted(set(names) - set(CAMERAS))
        if unknown or len(set(names)) != len(names):
            raise ValueError(
                f"--camera names static and ego, each at most once, got {', '.join(names)}"
            )
        if self.cameras and self.calibration is None:
            raise ValueError(
                "--camera needs --markers aruco --calibration FILE: the simulator's ground "
                "truth is of its own cameras"
            )
        if self.ask_prompt and self.prompt is not None:
            raise ValueError("RecordConfig: a prompt given and asked for")
        if self.calibration is not None and self.prompt is None and not self.ask_prompt:
            raise ValueError(
                "a real scene has no scenario to take the prompt from: give --prompt TEXT "
                "or --prompt ask"
            )


@dataclass
class RecordReport:
    saved: list[str] = field(default_factory=list)  # demo_N names written
    discarded: int = 0
    steps: int = 0


@dataclass(frozen=True)
class _Frame:
    seq: int
    images: dict[str, np.ndarray]
    state: JointState  # the joint state nearest the frames' capture time
    truth: Truth | None  # None in a real scene


@dataclass
class _Take:
    """One episode being recorded."""

    seed: int
    scenario: object  # civil.sim_robot.tasks.Scenario; None in a real scene
    reply: ResetReply
    prompts: list[str]
    frames: list[_Frame] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    success: bool = False
    halted: str = ""  # why the arm was stopped before a key ended the episode
    late: int = 0  # times the controller stopped the arm because this process was late
    started: float = field(default_factory=time.monotonic)


class _Inbox:
    """The driver's messages: frames and truths by frame seq, recent joint states."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._cond = threading.Condition()
        self._frames: dict[str, collections.OrderedDict[int, CameraFrame]] = {
            c: collections.OrderedDict() for c in CAMERAS
        }
        self._truths: collections.OrderedDict[int, Truth] = collections.OrderedDict()
        self._states: collections.deque[JointState] = collections.deque(maxlen=256)
        self.states = Latest(session, keys.state, JointState.decode, self._on_state)
        self.status = Latest(session, keys.status, DriverStatus.decode)
        self._subs: list[Latest] = [self.states, self.status]
        for cam in CAMERAS:
            self._subs.append(Latest(session, keys.camera(cam), CameraFrame.decode, self._on_frame))
        self._subs.append(Latest(session, truth_key(keys.robot), Truth.decode, self._on_truth))

    def _on_state(self, msg: JointState) -> None:
        with self._cond:
            self._states.append(msg)

    def _on_frame(self, msg: CameraFrame) -> None:
        with self._cond:
            if msg.camera in self._frames:
                _put(self._frames[msg.camera], msg.seq, msg)
                self._cond.notify_all()

    def _on_truth(self, msg: Truth) -> None:
        with self._cond:
            _put(self._truths, msg.frame_seq, msg)
            self._cond.notify_all()

    def has_truth(self, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._truths), timeout)

    def newest_seq(self) -> int:
        with self._cond:
            return max(self._frames["static"], default=0)

    def next_frame(self, after: int, timeout: float) -> _Frame | None:
        """The newest complete frame (both cameras and its truth) with a seq above
        ``after``; None after ``timeout`` s without one."""

        def complete() -> list[int]:
            seqs = set(self._truths)
            for c in CAMERAS:
                seqs &= set(self._frames[c])
            return sorted(s for s in seqs if s > after)

        with self._cond:
            if not self._cond.wait_for(lambda: complete() and self._states, timeout):
                return None
            seq = complete()[-1]
            frames = {c: self._frames[c][seq] for c in CAMERAS}
            t = frames["static"].capture_time
            state = min(self._states, key=lambda s: abs(s.time - t))
            images = {c: _rgb(f) for c, f in frames.items()}
            return _Frame(seq, images, state, self._truths[seq])

    def close(self) -> None:
        for sub in self._subs:
            sub.close()


class _CameraInbox:
    """A real scene's frames: each camera's newest frame (a driver's stream or an OpenCV
    device or file), the static camera's seq numbering them, and the joint state received
    nearest to the static frame (the cameras' and the driver's clocks are not one clock)."""

    def __init__(self, session: zenoh.Session, keys: Keys, sources: dict[str, int | str]) -> None:
        self._lock = threading.Lock()
        self._states: collections.deque[tuple[float, JointState]] = collections.deque(maxlen=256)
        self.states = Latest(session, keys.state, JointState.decode, self._on_state)
        self.status = Latest(session, keys.status, DriverStatus.decode)
        self.cameras: dict[str, Camera] = {}
        try:
            for name in CAMERAS:
                if name in sources:
                    self.cameras[name] = OpenCVCamera(name, sources[name])
                else:
                    self.cameras[name] = ZenohCamera(session, keys, name)
        except BaseException:
            self.close()
            raise

    def _on_state(self, msg: JointState) -> None:
        with self._lock:
            self._states.append((time.monotonic(), msg))

    def check_cameras(self, robot: str, calibration: Calibration) -> None:
        """Every camera delivers frames of the calibration's size within CAMERA_WAIT_S."""
        deadline = time.monotonic() + CAMERA_WAIT_S
        for name, cam in self.cameras.items():
            while (frame := cam.latest()) is None and time.monotonic() < deadline:
                time.sleep(0.02)
            if frame is None:
                if isinstance(cam, ZenohCamera):
                    raise RecordError(
                        f"robot {robot!r} publishes no {name} camera frames "
                        f"(civil/{robot}/camera/{name}): give --camera {name}=DEVICE|FILE"
                    )
                raise RecordError(f"camera {name}: no frame in {CAMERA_WAIT_S:g} s")
            want = getattr(calibration, name)
            h, w = frame.pixels.shape[:2]
            if (w, h) != (want.width, want.height):
                raise RecordError(
                    f"camera {name}: frames are {w}x{h} px, the calibration's {name} camera "
                    f"is {want.width}x{want.height}"
                )

    def newest_seq(self) -> int:
        frame = self.cameras["static"].latest()
        return frame.seq if frame is not None else 0

    def next_frame(self, after: int, timeout: float) -> _Frame | None:
        """The static camera's newest frame if its seq is above ``after``, with the ego
        camera's newest frame; None after ``timeout`` s without one."""
        deadline = time.monotonic() + timeout
        while True:
            static = self.cameras["static"].latest()
            ego = self.cameras["ego"].latest()
            with self._lock:
                states = list(self._states)
            if static is not None and static.seq > after and ego is not None and states:
                _, state = min(states, key=lambda s: abs(s[0] - static.received))
                return _Frame(static.seq, {"static": static.pixels, "ego": ego.pixels}, state, None)
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.005)

    def ended(self) -> str:
        """Why frames stopped coming, where a camera says (a video file at its end)."""
        ended = [n for n, c in self.cameras.items() if getattr(c, "ended", False)]
        return f"camera {ended[0]}: no more frames (the end of its file?)" if ended else ""

    def close(self) -> None:
        for sub in (self.states, self.status):
            sub.close()
        for cam in self.cameras.values():
            cam.close()


def _put(store: collections.OrderedDict, key: int, value: object, keep: int = 32) -> None:
    store[key] = value
    while len(store) > keep:
        store.popitem(last=False)


def _rgb(frame: CameraFrame) -> np.ndarray:
    px = np.asarray(frame.pixels)
    if frame.encoding.name == "BGR8":
        return np.ascontiguousarray(px[..., ::-1])
    if px.ndim == 2:
        return np.repeat(px[..., None], 3, axis=2)
    return px


class _World:
    """What ``Annotator`` reads of a simulator environment: its world."""

    def __init__(self, world) -> None:
        self.world = world


class Recorder:
    """One recording session. Create, :meth:`run` until the person quits or the device
    ends, then :meth:`close`."""

    def __init__(
        self,
        config: RecordConfig,
        device: Teleop,
        ground: Grounding,
        lock: DatasetLock,
        say: Callable[[str], None] = print,
        ask: Callable[[str], str] | None = None,
    ) -> None:
        """``ask`` reads one line from the person (``config.ask_prompt``): it is given the
        question and returns the answer, or raises :class:`RecordError` when the input
        closed."""
        self.config = config
        self.device = device
        self._print = say
        self._t0 = time.monotonic()
        self._telemetry: Telemetry | None = None
        self._scene_poses: Latest[SceneState] | None = None
        self._ask = ask
        if config.ask_prompt and ask is None:
            raise ValueError("RecordConfig.ask_prompt needs a way to ask (ask=)")
        self.report = RecordReport()
        self.period = 1.0 / config.control_hz
        self.keys = Keys(config.robot)
        self._clock_ticks = 0
        self._clock_s = 0.0
        self._clock_at = time.monotonic()  # when the clock last advanced
        self._reset_seq = 0
        self._session = open_client_session(config.zenoh)
        self._controller: ArmController | None = None
        self._mirror: SimMirror | None = None
        self._aruco: ArucoAnnotator | None = None
        self._writer: DatasetWriter | None = None
        self._inbox: _Inbox | _CameraInbox | None = None
        try:
            if config.calibration is None:
                self._inbox = _Inbox(self._session, self.keys)
            else:
                sources = dict(config.cameras)
                try:
                    self._inbox = _CameraInbox(self._session, self.keys, sources)
                except CameraError as exc:
                    raise RecordError(str(exc)) from None
            if self._inbox.states.wait(timeout=STATE_WAIT_S) is None:
                raise RecordError(
                    f"no joint state from civil/{config.robot}/state in {STATE_WAIT_S:g} s"
                )
            real = config.calibration is not None
            meta = self._real_meta(ground) if real else self._sim_meta(ground)
            if not config.kinesthetic:
                self._controller = self._start_controller()
            self._writer = DatasetWriter(config.out, meta, append=config.append, lock=lock)
            self._next_seed = max(config.seed, _next_source_index(config.out))
            self._open_telemetry(meta)
        except BaseException:
            self.close()
            raise

    def say(self, line: str) -> None:
        """A line to the person, and an event in the live view."""
        self._print(line)
        if self._telemetry is not None:
            self._telemetry.put(Event(time.monotonic() - self._t0, line))

    def _open_telemetry(self, meta: DatasetMeta) -> None:
        """The live view (``config.rerun``) with the dataset's cameras; in a simulator the
        scene's objects move with its SCENE_STATE poses."""
        static, ego = meta.cameras["static"], meta.cameras["ego"]
        self._telemetry = Telemetry(
            self.config.rerun,
            np.asarray(static.K),
            None if static.world_from_camera is None else np.asarray(static.world_from_camera),
            application="civil-record",
            ego_K=np.asarray(ego.K),
            ego_mount=None if ego.hand_from_camera is None else np.asarray(ego.hand_from_camera),
        )
        self._scene_poses = self._telemetry.follow_scene(self._session, self.keys, self._t0)

    def _show_frame(
        self, take: _Take, frame: _Frame, u: np.ndarray, inp: TeleopInput | None
    ) -> None:
        """One recorded step in the live view: the frames, the measured arm, the teleop's
        joint velocity target and the controller's smoothed command; in a real scene the
        marker cubes the static camera sees, where it sees them."""
        if self._telemetry is None or not self._telemetry.enabled:
            return
        c = self._controller
        state = frame.state
        markers = np.zeros((0, 3))
        if self._aruco is not None:
            markers = self._aruco.static_markers(frame.images["static"])
            markers = markers[np.isfinite(markers[:, 0])]
        self._telemetry.put(
            Tick(
                time=time.monotonic() - self._t0,
                tick=self._clock_ticks,
                q=state.q,
                gripper_width=state.gripper_width,
                target=u[:N_JOINTS],
                commanded=c.velocity if c is not None else state.dq,
                gripper_command=float(inp.gripper) if inp is not None else float("nan"),
                markers_cam=markers,
                markers_label="detected",
                static_image=frame.images["static"],
                ego_image=frame.images["ego"],
                episode_tick=len(take.frames),
            )
        )

    def _sim_meta(self, ground: Grounding) -> DatasetMeta:
        """The simulator's ground truth: its mirror, annotator and the dataset's meta."""
        from civil.sim_robot.collect import Annotator, dataset_meta  # noqa: PLC0415
        from civil.sim_robot.tasks import sample_scenario  # noqa: PLC0415

        assert isinstance(self._inbox, _Inbox)
        config = self.config
        if not self._inbox.has_truth(timeout=10.0):
            raise RecordError(
                f"no simulator ground truth on {truth_key(config.robot)}: markers and boxes "
                "come from the simulator (civil-record --robot sim), or from ArUco markers "
                "in a real scene (--markers aruco --calibration FILE)"
            )
        self._mirror = SimMirror()
        self._annotator = Annotator(ground)
        # The box order is civil-collect's: that of the split's first scenario, so that
        # a recording and a collection of the task append to one another.
        reference = sample_scenario(config.task, config.split, 0)
        self._mirror.load(reference.scene)
        box_order = self._annotator.relevant(_World(self._mirror.world), reference)
        self._box_order = box_order
        return dataset_meta(config.task, config.control_hz, reference.marked, box_order)

    def _real_meta(self, ground: Grounding) -> DatasetMeta:
        """A real scene: its cameras checked against the calibration, its annotator."""
        assert isinstance(self._inbox, _CameraInbox) and self.config.calibration is not None
        self._inbox.check_cameras(self.config.robot, self.config.calibration)
        self._aruco = ArucoAnnotator(self.config.calibration, ground.ground_library)
        return self._aruco.meta(self.config.task, self.config.control_hz)

    def _start_controller(self) -> ArmController:
        """civil-run's controller, planning within the stricter of the Franka's limits and
        those the driver advertises."""
        assert self._inbox is not None
        try:
            info = query_robot_info(self._session, self.keys)
            limits = limits_for_robot(ControllerConfig().limits, info)
        except LimitsError as exc:
            raise RecordError(f"robot {self.config.robot!r}: {exc}") from None
        self._limits = limits
        controller = ArmController(
            self._session, self.keys, self._inbox.states, ControllerConfig(limits=limits)
        )
        controller.start()
        return controller

    # ------------------------------------------------------------ the session

    @property
    def clock(self) -> float:
        """The control clock (s): the time of the control steps taken, still while the
        robot resets and an episode is written (while the recorder acts on a key)."""
        return self._clock_s

    def _tick_clock(self) -> None:
        now = time.monotonic()
        self._clock_s += now - self._clock_at
        self._clock_at = now
        self._clock_ticks += 1

    def run(self) -> RecordReport:
        self.say(
            f"civil-record: {self.config.task} into {self.config.out} "
            f"({self._writer.counts[0] if self._writer else 0} demonstrations there); "
            "Enter starts an episode"
        )
        take: _Take | None = None
        self._clock_at = time.monotonic()
        try:
            while True:
                inp = self._idle_step() if take is None else self._record_step(take)
                keys = inp.keys if inp is not None else ()
                for key in keys:
                    take, done = self._on_key(key, take)
                    if done:
                        return self.report
                if keys:
                    self._clock_at = time.monotonic()  # the clock stood still meanwhile
                if self.device.finished and not keys:
                    if take is not None:
                        self._stop_arm()
                        self._discard(take, "the teleop stopped sending")
                    return self.report
        except BaseException:
            self._stop_arm()
            raise

    def _idle_step(self) -> TeleopInput | None:
        time.sleep(self.period)
        self._tick_clock()
        return self.device.poll(self.clock)

    def _record_step(self, take: _Take) -> TeleopInput | None:
        """One control step: the device's input commands the arm whether or not a new
        frame came (a late frame must not stop the arm), and a new frame is recorded
        with the action then in force."""
        after = take.frames[-1].seq if take.frames else self._first_seq
        frame = self._inbox.next_frame(after, timeout=self.period)
        now = time.monotonic()
        if frame is None and now - self._last_frame_at > FRAME_TIMEOUT_S:
            if isinstance(self._inbox, _CameraInbox):
                why = self._inbox.ended() or "is the camera alive?"
                raise RecordError(f"no static camera frame for {FRAME_TIMEOUT_S:g} s: {why}")
            raise RecordError(
                f"no camera frame with ground truth for {FRAME_TIMEOUT_S:g} s: is the driver alive?"
            )
        self._tick_clock()
        inp = self.device.poll(self.clock)
        if take.halted:
            return inp
        u = self._act(inp)
        if frame is not None:
            self._last_frame_at = now
            take.frames.append(frame)
            take.actions.append(u)
            self._show_frame(take, frame, u, inp)
        status, _ = self._inbox.status.get()
        if status is not None and status.episode == take.reply.episode and status.success:
            take.success = True
        self._halt_if_needed(take, silent=inp is None)
        return inp

    def _act(self, inp: TeleopInput | None) -> np.ndarray:
        """Command the arm from the device's input; the step's action u (kinesthetic:
        filled in when the episode is saved)."""
        u = np.zeros(N_JOINTS + 1, np.float32)
        c = self._controller
        if c is None:
            return u
        if inp is not None:
            state, _ = self._inbox.states.get()
            assert state is not None
            c.set_target(resolved_rates(state.q, inp.twist, self._limits), inp.gripper)
        u[:N_JOINTS] = c.target  # silent: the last target, until the controller stops it
        u[N_JOINTS] = 1.0 if c.gripper_closed else 0.0
        return u

    def _halt_if_needed(self, take: _Take, silent: bool) -> None:
        """Stop the arm for good (until a key ends the episode) on a joint past its limit,
        a device silent for ``teleop_timeout_s`` or the episode's time up. A controller
        that stopped the arm because this process was late (a command gap, or a stale
        action while the device kept sending: a loaded computer) is counted and resumed:
        the controller brought the target to zero, the driver's watchdog held the arm."""
        c = self._controller
        reason = ""
        if c is not None and c.fault is not None:
            late = c.fault.reason == "command_gap" or (
                c.fault.reason == "stale_action" and not silent
            )
            if late:
                take.late += 1
                log.info("controller fault %s while recording; resumed", c.fault)
                c.begin_episode(self.config.teleop_timeout_s, float("inf"))
            else:
                reason = f"{c.fault.reason}: {c.fault.detail}"
        elif time.monotonic() - take.started >= self.config.max_seconds:
            reason = f"the episode reached {self.config.max_seconds:g} s"
        if reason:
            take.halted = reason
            self._stop_arm()
            self.say(f"arm stopped ({reason}); s saves the episode, d discards it, r redoes it")

    def _on_key(self, key: Key, take: _Take | None) -> tuple[_Take | None, bool]:
        """Act on one key; the episode now being recorded, and whether the session ends."""
        if take is None:
            return (self._start(self._next_seed) if key is Key.START else None), key is Key.QUIT
        if key is Key.START:
            return take, False
        self._stop_arm()
        if key is Key.KEEP and take.scenario is None:
            raise RecordError("the key 'keep' needs the simulator's success: save or discard")
        if key in (Key.SAVE, Key.KEEP):
            if key is Key.SAVE or take.success:
                self._save(take)
            else:
                self._discard(take, "not a success")
            self._next_seed = max(self._next_seed, take.seed + 1)
            return None, False
        why = {Key.REDO: "redo", Key.QUIT: "quit"}.get(key, "discarded")
        self._discard(take, why)
        return (self._start(take.seed) if key is Key.REDO else None), key is Key.QUIT

    # ------------------------------------------------------------ episodes

    def _start(self, seed: int) -> _Take:
        asked = self._ask_prompt() if self.config.ask_prompt else None
        # A sample request: a simulator loads the scenario, a real arm goes home.
        doc = json.dumps(
            {"sample": {"task": self.config.task, "split": self.config.split, "seed": seed}}
        )
        reply = self._reset(doc)
        prompt = asked or self.config.prompt
        if self._aruco is not None:
            # Frames captured while the arm moved home are not the episode's.
            assert isinstance(self._inbox, _CameraInbox)
            self._first_seq = self._inbox.newest_seq()
            assert prompt is not None
            take = _Take(seed, None, reply, [prompt])
        else:
            take = self._start_sim(seed, reply, prompt)
        if self._controller is not None:
            self._controller.begin_episode(self.config.teleop_timeout_s, float("inf"))
        take.started = self._last_frame_at = time.monotonic()
        if self._telemetry is not None and self._telemetry.enabled:
            try:
                scenario = scenario_of(reply)
            except RunError:
                scenario = {}
            self._telemetry.put(EpisodeReset.of(take.started - self._t0, reply.episode, scenario))
        self.say(f"recording: {self.config.task} seed {seed}, prompt {' / '.join(take.prompts)!r}")
        return take

    def _ask_prompt(self) -> str:
        assert self._ask is not None
        while True:
            line = self._ask("prompt for this episode (what you would tell the robot): ").strip()
            if line:
                return line

    def _start_sim(self, seed: int, reply: ResetReply, prompt: str | None) -> _Take:
        from civil.sim_robot.tasks import Scenario  # noqa: PLC0415

        try:
            scenario = Scenario.from_json(reply.message)
        except Exception as exc:
            raise RecordError(f"the driver's reset reply holds no scenario ({exc})") from None
        # Frames rendered before the reset may still arrive: record from the first frame
        # whose ground truth is of this episode.
        self._first_seq = self._first_frame_of(reply.episode)
        assert self._mirror is not None
        self._mirror.load(scenario.scene)
        prompts = [prompt] if prompt else list(scenario.prompts)
        return _Take(seed, scenario, reply, prompts)

    def _reset(self, doc: str) -> ResetReply:
        self._reset_seq += 1
        request = ResetRequest(seq=self._reset_seq, scene=doc).encode()
        c = self._controller
        if c is not None:
            c.stop_motion()
            c.end_episode()
        silent = c.silent() if c is not None else _nothing()
        with silent:
            replies = list(
                self._session.get(self.keys.reset, payload=request, timeout=RESET_REPLY_S)
            )
            if not replies or replies[0].ok is None:
                raise RecordError("the driver did not answer the reset request")
            try:
                reply = ResetReply.decode(replies[0].ok.payload.to_bytes())
            except ProtocolError as exc:
                raise RecordError(f"malformed reset reply: {exc}") from None
            if not reply.ok:
                raise RecordError(f"the driver refused the scenario: {reply.message}")
            if c is not None:
                held = reply.message.startswith("{") and bool(
                    json.loads(reply.message).get("in_gripper")
                )
                c.reset(gripper_closed=held)
        return reply

    def _first_frame_of(self, episode: int, timeout: float = 10.0) -> int:
        """The seq just before the first frame rendered after reset ``episode``."""
        assert isinstance(self._inbox, _Inbox)
        deadline = time.monotonic() + timeout
        after = 0
        while time.monotonic() < deadline:
            frame = self._inbox.next_frame(after, timeout=deadline - time.monotonic())
            if frame is None:
                break
            if frame.truth.episode >= episode:
                return frame.seq - 1
            after = frame.seq
        raise RecordError(f"no camera frame of the new episode within {timeout:g} s of the reset")

    def _stop_arm(self) -> None:
        if self._controller is not None:
            self._controller.stop_motion()
            self._controller.end_episode()

    def _discard(self, take: _Take, why: str) -> None:
        self.report.discarded += 1
        self.say(f"{why}: episode of seed {take.seed} dropped ({len(take.frames)} steps)")

    def _save(self, take: _Take) -> None:
        if not take.frames:
            self._discard(take, "nothing recorded")
            return
        episode, seen = self._episode(take)
        assert self._writer is not None
        name = self._writer.add(episode)
        self.report.saved.append(name)
        self.report.steps += len(episode)
        n = len(episode)
        times = [f.state.time for f in take.frames]
        every = 1e3 * (times[-1] - times[0]) / (n - 1) if n > 1 else 0.0
        self.say(
            f"saved {name}: {n} steps ({n * self.period:.1f} s at {self.config.control_hz:g} Hz; "
            f"frames came every {every:.0f} ms), seed {take.seed}, "
            f"success {'yes' if take.success else 'no'}, markers seen {seen:.0f}%, "
            f"relevant {', '.join(episode.attrs['relevant']) or 'none'}"
            + (f", arm stopped early ({take.halted})" if take.halted else "")
            + (f", {take.late} stops of a late recorder" if take.late else "")
        )

    def _episode(self, take: _Take) -> tuple[Episode, float]:
        """The take as the dataset's episode, annotated as civil-collect annotates (a real
        scene: from its ArUco markers)."""
        if self._aruco is not None:
            rows, relevant = self._annotate_real(take)
            attrs = {"scenario": _scenario_attr(take.reply.message, self.config.task), "seen": True}
        else:
            rows, relevant = self._annotate_sim(take)
            attrs = {"scenario": take.reply.message, "seen": bool(take.scenario.seen)}
        actions = _kinesthetic_actions(take.frames) if self._controller is None else take.actions
        markers = np.stack(rows["markers"])
        seen = 100.0 * float(np.mean(~np.isnan(markers[:, 0]))) if markers.shape[1] else 0.0
        episode = Episode(
            **{k: np.stack(v) for k, v in rows.items()},
            actions=np.stack(actions).astype(np.float32),
            attrs={
                **attrs,
                "prompts": list(take.prompts),
                "relevant": list(relevant),
                "success": take.success,
                "source_index": take.seed,
                "tail_steps": 0,
                "action_noise": 0.0,
                "robot_in_mask": False,
                "teleop": "kinesthetic" if self.config.kinesthetic else self.config.teleop_name,
                "arm_stopped": take.halted,
                "late_stops": take.late,
            },
        )
        return episode, seen

    def _annotate_real(self, take: _Take) -> tuple[dict[str, list[np.ndarray]], tuple[str, ...]]:
        assert self._aruco is not None
        relevant = self._aruco.relevant(take.prompts)
        rows: dict[str, list[np.ndarray]] = {k: [] for k in Episode.OBS_KEYS}
        for frame in take.frames:
            rows["state"].append(
                np.append(frame.state.q, frame.state.gripper_width).astype(np.float32)
            )
            a = self._aruco.frame(
                frame.images["static"], frame.images["ego"], frame.state.q, relevant
            )
            for key in Episode.OBS_KEYS[1:]:
                rows[key].append(getattr(a, key))
        return rows, relevant

    def _annotate_sim(self, take: _Take) -> tuple[dict[str, list[np.ndarray]], tuple[str, ...]]:
        assert self._mirror is not None
        scenario = dataclasses.replace(take.scenario, prompts=tuple(take.prompts))
        world = _World(self._mirror.world)
        self._mirror.observe(take.frames[0].truth)
        relevant = self._annotator.relevant(world, scenario)
        rows: dict[str, list[np.ndarray]] = {k: [] for k in Episode.OBS_KEYS}
        for frame in take.frames:
            seg = self._mirror.observe(frame.truth)
            rows["state"].append(
                np.append(frame.state.q, frame.state.gripper_width).astype(np.float32)
            )
            rows["static_image"].append(frame.images["static"])
            rows["ego_image"].append(frame.images["ego"])
            rows["ego_pose"].append(seg.ego_pose.astype(np.float32))
            for k, v in self._annotator.frame(
                world, seg, scenario, relevant, self._box_order
            ).items():
                rows[k].append(v)
        return rows, relevant

    # ------------------------------------------------------------ closing

    def close(self, consolidate: bool = True) -> None:
        """Stop the arm, make the file one self-contained dataset, let go of the robot."""
        if self._controller is not None:
            self._controller.close()
            self._controller = None
        if self._scene_poses is not None:
            self._scene_poses.close()
            self._scene_poses = None
        if self._telemetry is not None:
            self._telemetry.close()
            self._telemetry = None
        if self._writer is not None:
            if consolidate:
                self._writer.consolidate()
            else:
                self._writer.close()
            self._writer = None
        if self._mirror is not None:
            self._mirror.close()
            self._mirror = None
        if self._inbox is not None:
            self._inbox.close()
            self._inbox = None
        self._session.close()

    _first_seq = 0
    _last_frame_at = 0.0
    _limits = FRANKA


class Grounding(Protocol):
    """The language grounding (``grounding.GroundingProcess``)."""

    def __call__(self, prompts: list[str], scenario: object) -> tuple[str, ...]: ...

    def ground_library(self, prompts: list[str], library: list[list]) -> tuple[str, ...]: ...


def _scenario_attr(message: str, task: str) -> str:
    """A real scene's ``scenario`` attribute: the driver's reset reply where it is a JSON
    object, else the task and the reply's text."""
    if message.startswith("{"):
        try:
            if isinstance(json.loads(message), dict):
                return message
        except json.JSONDecodeError:
            pass
    return json.dumps({"task": task, "reset_reply": message})


class _nothing:  # noqa: N801 (a context manager standing in for ArmController.silent)
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _kinesthetic_actions(frames: list[_Frame]) -> list[np.ndarray]:
    """u for a guided arm: the measured mean joint velocity over each control period
    (rad/s), the last step's measured velocity; the gripper closed while the fingers
    close or stay closed."""
    out = []
    closed = frames[0].state.gripper_width < GRIPPER_CLOSED_BELOW_M
    for i, frame in enumerate(frames):
        s = frame.state
        if i + 1 < len(frames):
            nxt = frames[i + 1].state
            dt = nxt.time - s.time
            dq = (nxt.q - s.q) / dt if dt > 0 else s.dq
            change = nxt.gripper_width - s.gripper_width
            if change < -GRIPPER_CLOSING_M:
                closed = True
            elif change > GRIPPER_CLOSING_M:
                closed = False
        else:
            dq = s.dq
        out.append(np.append(dq, 1.0 if closed else 0.0).astype(np.float32))
    return out


def _next_source_index(path: Path) -> int:
    """The scenario seed after the highest an existing dataset's demonstrations used."""
    if not Path(path).exists():
        return 0
    with Dataset(path) as ds:
        used = [int(ds.group(n).attrs.get("source_index", -1)) for n in ds.names()]
    return max(used, default=-1) + 1
