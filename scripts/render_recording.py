"""Render a Rerun recording in Rerun's own web viewer under headless Chromium; save a PNG.

    python scripts/render_recording.py run.rrd --out run.png [--width 1600 --height 1000]
                                       [--wait 5] [--settle 60] [--timeout 300]
                                       [--only-view NAME] [--json]

It serves the recording with ``rerun --serve-web`` on free local ports, opens the viewer
in Debian's ``chromium`` (headless, WebGL on the SwiftShader software rasterizer, driven
through the DevTools protocol), waits until the viewer holds the recording and its
blueprint's views and its state has stopped changing, lets it render for ``--wait``
seconds, and takes a screenshot of the whole page once no view reports anything, or after
``--settle`` more seconds (a viewer still reading the recording on a loaded machine
reports the transforms it has not read yet as missing, then clears them). ``--only-view NAME``: once the
recording is loaded, a blueprint with that one of its views alone, filling the page, is
sent to the viewer and made active.

What the viewer reported comes from two places:

- each view's reports: the errors and warnings a view shows behind the icon in its
  header ("No transform path from ... to the view's target frame", "Pinhole is not
  connected ..."), read from the viewer's own state (``WebHandle.viewer_state()``);
- the browser console: the viewer's ``WARN``/``ERROR`` log lines (a mesh that fails to
  load lands here), uncaught exceptions and failed requests. What headless Chromium on
  a machine without a network always says (the software rasterizer, fonts and examples
  that cannot be fetched, window commands a page cannot obey) is listed apart as noise.

Exit status: 0 when nothing was reported, 1 when something was (the PNG is written all
the same), 2 when it could not render (no chromium, no rerun, a timeout). Every process
it starts is ended on the way out, also after an error, a timeout or SIGTERM.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from websockets.sync.client import ClientConnection, connect

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
SETTLE_S = 60.0  # how long reported problems get to clear once the viewer renders

# Console lines that any headless, offline Chromium prints for this viewer; not the
# recording's doing.
NOISE = (
    "Software rasterizer detected",
    "Unhandled egui viewport command",
    "is not supported on web",
    "deprecated parameters for the initialization function",
    'values for "',  # query parameters the page did not get ("notebook", "persist")
    "Failed to load examples",
    "Failed to fetch",  # the examples manifest on app.rerun.io
    "No available adapters",  # no WebGPU: the viewer falls back to WebGL
)

# Injected before the viewer's own scripts: keep warnings, errors and uncaught exceptions
# in a list the script reads, and drop debug output (the viewer logs every shader it
# compiles at debug level; passed on, that costs minutes under a software rasterizer).
CONSOLE_HOOK = """
(() => {
  const kept = (window.__civil_console = []);
  for (const level of ["warn", "error"]) {
    const original = console[level].bind(console);
    console[level] = (...args) => {
      kept.push([level, args.map(String).join(" ")]);
      original(...args);
    };
  }
  console.debug = () => {};
  console.trace = () => {};
  window.addEventListener("error", (e) => kept.push(["exception", String(e.message)]));
  window.addEventListener("unhandledrejection", (e) => kept.push(["exception", String(e.reason)]));
})();
"""


class RenderError(Exception):
    """The recording could not be rendered (a missing program, a timeout, a crash)."""


@dataclass
class ViewReport:
    name: str
    kind: str  # "3D", "2D", "TimeSeries", "TextLog", ...
    origin: str
    reports: list[tuple[str, str]]  # (level, message), as the view shows them


@dataclass
class Render:
    png: str
    views: list[ViewReport] = field(default_factory=list)
    console: list[tuple[str, str]] = field(default_factory=list)  # (level, text)
    noise: list[tuple[str, str]] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        out = [
            f"view {v.name!r} ({v.kind}, {v.origin}): {level}: {message}"
            for v in self.views
            for level, message in v.reports
        ]
        out += [f"console {level}: {text}" for level, text in self.console]
        return out


# --- the viewer's state: a protobuf message, read with a minimal wire-format decoder ---
#
# rerun 0.46's ViewerState (rerun.viewer_control.v1alpha1), the fields read here:
#   2: the active recording's store id      5: repeated view
#   view: 1 id, 2 class ("3D"), 3 name, 4 origin, 6: repeated report {1 level, 2 message}


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, i


def _fields(buf: bytes) -> list[tuple[int, Any]]:
    """The (field number, value) pairs of one message: ints for varints, bytes for
    length-delimited fields and fixed-width ones."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i : i + n], i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = buf[i : i + n], i + n
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        out.append((number, value))
    return out


def parse_viewer_state(buf: bytes) -> tuple[str, list[ViewReport]]:
    """The active recording's store id ("" before one is loaded) and the views."""
    recording, views = "", []
    for number, value in _fields(buf):
        if number == 2 and isinstance(value, bytes):
            recording = value.decode()
        elif number == 5 and isinstance(value, bytes):
            strings: dict[int, str] = {}
            reports = []
            for n, v in _fields(value):
                if n == 6:
                    report = dict(_fields(v))
                    reports.append((report.get(1, b"").decode(), report.get(2, b"").decode()))
                elif n in (1, 2, 3, 4):
                    strings[n] = v.decode()
            views.append(
                ViewReport(strings.get(3, ""), strings.get(2, ""), strings.get(4, ""), reports)
            )
    return recording, sorted(views, key=lambda v: v.name)


# --- processes ---


def find_chromium() -> str | None:
    for name in CHROMIUM_NAMES:
        if path := shutil.which(name):
            return path
    return None


def find_rerun() -> str | None:
    """The rerun CLI beside this Python (the virtual environment's), else on PATH."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else shutil.which("rerun")


@contextlib.contextmanager
def started(cmd: list[str], log: Path, pattern: str, timeout_s: float) -> Iterator[re.Match[str]]:
    """Start ``cmd`` in its own process group, its output to ``log``, wait for a line
    that matches ``pattern`` and yield the match; the whole group is ended on the way
    out."""
    with log.open("wb") as sink:
        proc = subprocess.Popen(
            cmd,
            stdout=sink,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
    name = Path(cmd[0]).name
    try:
        deadline = time.monotonic() + timeout_s
        while not (match := re.search(pattern, log.read_text(errors="replace"))):
            if proc.poll() is not None:
                tail = log.read_text(errors="replace").strip().splitlines()[-3:]
                raise RenderError(f"{name} exited ({proc.returncode}): {' / '.join(tail)}")
            if time.monotonic() > deadline:
                raise RenderError(f"{name} did not start in {timeout_s:.0f} s")
            time.sleep(0.1)
        yield match
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


class DevTools:
    """One page of Chromium over the DevTools protocol."""

    def __init__(self, ws: ClientConnection, deadline: float) -> None:
        self._ws = ws
        self._deadline = deadline  # time.monotonic() by which every answer must be in
        self._next_id = 0
        self.log_entries: list[dict[str, Any]] = []  # Log.entryAdded: failed requests

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._next_id += 1
        self._ws.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        while True:
            left = self._deadline - time.monotonic()
            if left <= 0:
                raise RenderError(f"timed out waiting for Chromium to answer {method}")
            try:
                message = json.loads(self._ws.recv(timeout=left))
            except TimeoutError:
                continue
            if message.get("method") == "Log.entryAdded":
                self.log_entries.append(message["params"]["entry"])
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RenderError(f"{method}: {message['error'].get('message')}")
                return message["result"]

    def evaluate(self, expression: str) -> Any:
        result = self.call(
            "Runtime.evaluate",
            expression=expression,
            returnByValue=True,
            awaitPromise=True,
        )
        if "exceptionDetails" in result:
            raise RenderError(f"{expression[:40]}...: {result['exceptionDetails'].get('text')}")
        return result["result"].get("value")


def chromium_command(chromium: str, user_data_dir: str, width: int, height: int) -> list[str]:
    cmd = [
        chromium,
        "--headless=new",
        "--remote-debugging-port=0",
        f"--user-data-dir={user_data_dir}",
        f"--window-size={width},{height}",
        # WebGL without a GPU: ANGLE on SwiftShader.
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--no-first-run",
        "--no-default-browser-check",
        "--disable-extensions",
        "--disable-background-networking",
        "--mute-audio",
        "--hide-scrollbars",
    ]
    if os.geteuid() == 0:
        cmd.append("--no-sandbox")  # Chromium refuses to run as root inside its sandbox
    return [*cmd, "about:blank"]


def _read_state(page: DevTools) -> bytes | None:
    value = page.evaluate("window._handle ? Array.from(window._handle.viewer_state()) : null")
    return None if value is None else bytes(value)


def render(
    rrd: Path,
    out: Path,
    width: int = 1600,
    height: int = 1000,
    wait_s: float = 5.0,
    timeout_s: float = 300.0,
    only_view: str | None = None,
    settle_s: float = SETTLE_S,
) -> Render:
    """Render ``rrd`` in the web viewer, write the screenshot to ``out`` and return what the
    viewer reported. Raises RenderError when it cannot."""
    chromium, rerun = find_chromium(), find_rerun()
    if chromium is None:
        raise RenderError(f"no Chromium on PATH (looked for {', '.join(CHROMIUM_NAMES)})")
    if rerun is None:
        raise RenderError("no rerun CLI beside this Python or on PATH")
    if not rrd.is_file():
        raise RenderError(f"no recording at {rrd}")
    deadline = time.monotonic() + timeout_s
    serve = [
        rerun,
        "--bind",
        "127.0.0.1",
        "--serve-web",
        "--web-viewer-port",
        "0",
        "--port",
        "0",
        "--hide-welcome-screen",
        str(rrd),
    ]
    with (
        tempfile.TemporaryDirectory(prefix="civil-render-") as tmp,
        started(serve, Path(tmp) / "rerun.log", r"connect at (http://\S+)", 60) as viewer,
        started(
            chromium_command(chromium, f"{tmp}/profile", width, height),
            Path(tmp) / "chromium.log",
            r"DevTools listening on ws://[^:]+:(\d+)/",
            60,
        ) as devtools,
    ):
        port = devtools.group(1)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            target = next(t for t in json.load(r) if t["type"] == "page")
        with connect(target["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
            page = DevTools(ws, deadline)
            page.call("Page.enable")
            page.call("Log.enable")
            page.call("Page.addScriptToEvaluateOnNewDocument", source=CONSOLE_HOOK)
            page.call(
                "Emulation.setDeviceMetricsOverride",
                width=width,
                height=height,
                deviceScaleFactor=1,
                mobile=False,
            )
            page.call("Page.navigate", url=viewer.group(1))
            state = _wait_until_loaded(page, deadline)
            if only_view is not None:
                _show_only(viewer.group(1), state, only_view)
                state = _wait_until_loaded(page, deadline, [only_view])
            time.sleep(wait_s)  # frames under the software rasterizer
            state = _settled(page, deadline, settle_s)
            shot = page.call("Page.captureScreenshot", format="png")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(base64.b64decode(shot["data"]))
            console = page.evaluate("window.__civil_console || []")
            return _report(out, state, console, page.log_entries)


def _wait_until_loaded(
    page: DevTools, deadline: float, view_names: list[str] | None = None
) -> bytes:
    """Poll the viewer's state until it holds a recording with views (with exactly
    ``view_names`` where given) and has not changed over two polls a second apart."""
    previous, stable = None, 0
    while time.monotonic() < deadline:
        state = _read_state(page)
        if state is not None:
            recording, views = parse_viewer_state(state)
            wanted = view_names is None or [v.name for v in views] == view_names
            if recording and views and wanted:
                stable = stable + 1 if state == previous else 0
                if stable >= 2:
                    return state
            previous = state
        time.sleep(1.0)
    raise RenderError("the viewer had not loaded the recording, or was still changing, in time")


def _settled(page: DevTools, deadline: float, settle_s: float) -> bytes:
    """The viewer's state once no view reports anything, or after ``settle_s`` more
    seconds of reports: a viewer still taking in a recording on a loaded machine reports
    the transforms it has not read yet as missing, and they go once it has read them."""
    until = min(deadline, time.monotonic() + settle_s)
    while True:
        state = _read_state(page) or b""
        _, views = parse_viewer_state(state)
        if not any(v.reports for v in views) or time.monotonic() >= until:
            return state
        time.sleep(1.0)


def _show_only(viewer_url: str, state: bytes, name: str) -> None:
    """Send the viewer a blueprint with the view ``name`` alone, through the gRPC server
    that serves the recording, for the recording already loaded."""
    import rerun as rr  # noqa: PLC0415
    import rerun.blueprint as rrb  # noqa: PLC0415

    recording, views = parse_viewer_state(state)
    view = next((v for v in views if v.name == name), None)
    kinds = {
        "3D": rrb.Spatial3DView,
        "2D": rrb.Spatial2DView,
        "TimeSeries": rrb.TimeSeriesView,
        "TextLog": rrb.TextLogView,
    }
    if view is None or view.kind not in kinds:
        raise RenderError(f"no view {name!r} to show alone: {[v.name for v in views]}")
    # The store id reads "Recording:<application id>:<recording id>".
    _, application_id, recording_id = recording.split(":", 2)
    grpc_url = urllib.parse.parse_qs(urllib.parse.urlsplit(viewer_url).query)["url"][0]
    stream = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
    stream.connect_grpc(grpc_url)
    stream.send_blueprint(
        rrb.Blueprint(kinds[view.kind](name=view.name, origin=view.origin), collapse_panels=True),
        make_active=True,
    )
    stream.flush()
    stream.disconnect()


def _report(
    out: Path,
    state: bytes,
    console: list[list[str]],
    log_entries: list[dict[str, Any]],
) -> Render:
    _, views = parse_viewer_state(state)
    result = Render(png=str(out), views=views)
    entries = [(level, text) for level, text in console]
    for entry in log_entries:
        if entry["level"] in ("warning", "error"):
            url = entry.get("url", "")
            local = url.startswith(("http://127.0.0.1", "http://localhost"))
            text = f"{entry['text']} {url}".strip()
            # A request that left this machine failed because there is no network.
            entries.append((entry["level"] if local or not url else "offline", text))
    for level, text in entries:
        noise = level == "offline" or any(n in text for n in NOISE)
        (result.noise if noise else result.console).append((level, text))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd", type=Path, help="a Rerun recording (.rrd)")
    parser.add_argument("--out", type=Path, required=True, help="the PNG to write")
    parser.add_argument("--width", type=int, default=1600, help="page width (px)")
    parser.add_argument("--height", type=int, default=1000, help="page height (px)")
    parser.add_argument("--wait", type=float, default=5.0, help="seconds to render once loaded (s)")
    parser.add_argument("--timeout", type=float, default=300.0, help="overall limit (s)")
    parser.add_argument(
        "--settle",
        type=float,
        default=SETTLE_S,
        help="once rendering, how long views that report problems get to clear them (s)",
    )
    parser.add_argument("--only-view", metavar="NAME", help="show this view alone")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    # SIGTERM unwinds like Ctrl-C, through the clean-up of every process started.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(2))
    try:
        result = render(
            args.rrd,
            args.out,
            args.width,
            args.height,
            args.wait,
            args.timeout,
            args.only_view,
            args.settle,
        )
    except RenderError as exc:
        print(f"render_recording: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({**asdict(result), "problems": result.problems}))
    else:
        print(f"wrote {result.png}")
        for view in result.views:
            print(f"  view {view.name!r} ({view.kind}, {view.origin}): {len(view.reports)} reports")
        for problem in result.problems:
            print(f"  {problem}")
    return 1 if result.problems else 0


if __name__ == "__main__":
    sys.exit(main())
