"""The runtime under load: policy-tick latency per stage, loop jitter, deadline misses and
resident memory over a long run at the default rates, for the shipped model and a
paper-size (ResNet-18) model, each with float32 encoders and with int8 ones (calibrated
on a dataset's frames, as ``civil-export --int8`` does); and onnxruntime against torch
eager for the same models.

    python bench/bench_runtime.py [--minutes 10] [--models NAME ...] [--calibrate DATA] [--json]

The encoders run on their own threads as frames arrive (``civil.runtime.encoding``): the
tick is observe .. target set on the newest features; ``encode_static`` / ``encode_ego``
are each encoder's time per frame, ``feature_age`` how old the static frame the tick's
features came from is, and ``frame_to_target`` that frame's arrival to the target set;
``feature_wait`` how long a tick waited for static features newer than its last tick's,
``phase_shift`` how much earlier than one period after the last each tick was scheduled
(the ticks' phase following the static features; ``civil.runtime.loop``).

Each model runs ``civil-run --robot sim`` (a real simulated driver over Zenoh, cameras at
10 Hz, the policy at the model's 10 Hz, Ruckig at 250 Hz) for back-to-back episodes until
the time is up (then SIGINT: the runtime stops the arm and reports); the runtime's peak resident memory (VmHWM) is measured in a separate process
that loads the runtime and the model and runs 20 ticks. The engine comparison times one encoder+policy tick on the same inputs in
onnxruntime and in torch eager mode, interleaved, in this process.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from civil.export.onnx_export import _graphs, export, quantise_model_dir, specs
from civil.runtime.app import SHIPPED_MODEL
from civil.runtime.policy import PolicyRunner
from civil.trainer.checkpoint import load_checkpoint, save_checkpoint
from civil.trainer.config import preset
from civil.trainer.model import CivilModel

K = [[180.0, 0, 100], [0, 180.0, 100], [0, 0, 1]]
# A pick dataset of the reproduction (its frames calibrate the int8 encoders).
DEFAULT_DATA = Path.home() / "civil-runs/r34/pick/seed0-data.hdf5"
MODELS = ("shipped float32", "shipped int8", "paper float32", "paper int8")


def preset_model(work: Path, name: str) -> tuple[Path, Path]:
    """An untrained CIVIL model of a preset, exported like any other: latency and memory
    do not depend on the weights."""
    meta = json.loads((SHIPPED_MODEL / "civil_model.json").read_text())["common"]
    cfg = preset(name, "civil")
    model = CivilModel(cfg.model, with_causal=True).eval()
    ckpt = work / f"{name}.pt"
    ck_meta = {
        "task": meta["task"],
        "frame_rate_hz": meta["policy_rate_hz"],
        "cameras": meta["cameras"],
        "marker_dim": 6,
        "marked": meta["marked"],
        "relevant": meta["relevant"],
        "method": "civil",
        "history": cfg.model.history,
    }
    save_checkpoint(ckpt, model, cfg, ck_meta, {})
    export(ckpt, work / name)
    return ckpt, work / name


def run_model(model: Path, seconds: float) -> dict[str, float]:
    """``civil-run`` for ``seconds`` of back-to-back episodes: more episodes are asked for
    than can fit, and at the deadline the run gets SIGINT, on which the runtime stops the
    arm and prints its summary (``stopped_by`` then names the signal)."""
    episodes = max(1, int(seconds / 4.0) + 1)  # no episode ends in under 4 s
    cmd = [
        sys.executable,
        "-m",
        "civil.runtime.cli",
        "--robot",
        "sim",
        "--model",
        str(model),
        "--episodes",
        str(episodes),
        "--json",
    ]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=seconds)
        ended_by = "episodes"
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        ended_by = "time"
    wall = time.perf_counter() - t0
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"civil-run failed: {err[-2000:]}")
    s = json.loads(lines[-1])
    s["wall_s"] = wall
    s["ended_by"] = ended_by
    for k, v in (s.get("driver") or {}).items():  # what the driver counted of the commands
        s[f"driver_{k}"] = v
    return s


def runtime_rss_mib(model: Path) -> float:
    """Resident memory of a process that loaded the runtime and the model, nothing else."""
    code = (
        "import sys\n"
        "from civil.runtime.policy import PolicyRunner\n"
        "import civil.runtime.app, civil.runtime.telemetry\n"
        "import numpy as np\n"
        f"p = PolicyRunner({str(model)!r})\n"
        "m = p.meta\n"
        "for _ in range(20):\n"
        "    s = p.encode_static(np.zeros((200, 200, 3), np.uint8)); e = p.encode_ego(np.zeros((84, 84, 3), np.uint8))\n"
        "    p.push(np.zeros(8, np.float32), s, e); p.act()\n"
        # VmHWM belongs to this process image; ru_maxrss would carry the parent's over exec.
        "print([int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmHWM')][0] / 1024)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    return float(out.strip().splitlines()[-1])


def engines(model_dir: Path, ckpt: Path, runs: int = 60) -> dict[str, float]:
    """One tick (static + ego encoders + policy, batch 1) in onnxruntime and torch eager."""
    runner = PolicyRunner(model_dir)
    static = np.random.default_rng(0).integers(0, 255, (200, 200, 3), dtype=np.uint8)
    ego = np.random.default_rng(1).integers(0, 255, (84, 84, 3), dtype=np.uint8)

    def ort_tick() -> None:
        s = runner.encode_static(static)
        e = runner.encode_ego(ego)
        runner.push(np.zeros(8, np.float32), s, e)
        runner.act()

    out = {}
    times = {"onnxruntime": [], "torch eager": []}
    torch.set_num_threads(1)
    ck = load_checkpoint(ckpt)
    g = _graphs(ck)
    pol_args = tuple(torch.zeros(spec.shape) for spec in specs(ck)["policy"][0])
    s_in, e_in = torch.from_numpy(static)[None], torch.from_numpy(ego)[None]

    def torch_tick() -> None:
        with torch.inference_mode():
            g["static_encoder"](s_in)
            g["ego_encoder"](e_in)
            g["policy"](*pol_args)

    for _ in range(5):
        for _ in range(runs // 5):
            t0 = time.perf_counter()
            ort_tick()
            times["onnxruntime"].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            torch_tick()
            times["torch eager"].append((time.perf_counter() - t0) * 1e3)
    for k, v in times.items():
        if v:
            out[f"{k}_tick_ms_p50"] = float(np.median(v))
            out[f"{k}_tick_ms_p99"] = float(np.percentile(v, 99))
    return out


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--minutes", type=float, default=10.0, help="of civil-run per model")
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    p.add_argument(
        "--calibrate",
        type=Path,
        default=DEFAULT_DATA,
        help="the dataset (HDF5) whose frames calibrate the int8 encoders",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if any(m.endswith("int8") for m in args.models) and not args.calibrate.is_file():
        p.error(f"--calibrate: no dataset at {args.calibrate} (civil-collect writes one)")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        fast_ckpt, fast_dir = preset_model(work, "fast")
        paper_ckpt, paper_dir = preset_model(work, "paper")
        # The shipped model is the trained one, its int8 variant held to the export's
        # parity check; the paper-size model is untrained (latency does not depend on the
        # weights), so its int8 variant's parity is not checked. The engine comparison
        # runs the architecture untrained, for which both engines have the weights.
        # Per model: the directory civil-run runs, and the directory and checkpoint the
        # engine comparison runs (the shipped float model has no checkpoint: its untrained
        # architecture stands in; the int8 variants run their own int8 encoders against
        # the float torch graphs).
        dirs = {
            "shipped float32": (SHIPPED_MODEL, fast_dir, fast_ckpt),
            "paper float32": (paper_dir, paper_dir, paper_ckpt),
        }
        if "shipped int8" in args.models:
            quantise_model_dir(SHIPPED_MODEL, work / "shipped-int8", args.calibrate)
            dirs["shipped int8"] = (work / "shipped-int8", work / "shipped-int8", fast_ckpt)
        if "paper int8" in args.models:
            quantise_model_dir(paper_dir, work / "paper-int8", args.calibrate, tolerance=1e9)
            dirs["paper int8"] = (work / "paper-int8", work / "paper-int8", paper_ckpt)
        for name in args.models:
            model, engine_dir, ckpt = dirs[name]
            r = run_model(model, args.minutes * 60)
            r["runtime_rss_mib"] = runtime_rss_mib(model)
            r.update(engines(engine_dir, ckpt))
            r["onnxruntime_speedup"] = r["torch eager_tick_ms_p50"] / r["onnxruntime_tick_ms_p50"]
            results[name] = r
    keys = [
        "episodes",
        "steps",
        "wall_s",
        "ended_by",
        "stopped_by",
        "policy_tick_ms_p50",
        "policy_tick_ms_p99",
        "model_precision",
        "encode_static_ms_p50",
        "encode_static_ms_p99",
        "encode_ego_ms_p50",
        "encode_ego_ms_p99",
        "ready_static_ms_p50",
        "ready_static_ms_p99",
        "ready_ego_ms_p50",
        "ready_ego_ms_p99",
        "feature_age_ms_p50",
        "feature_age_ms_p99",
        "frame_to_target_ms_p50",
        "frame_to_target_ms_p99",
        "feature_wait_ms_p50",
        "feature_wait_ms_p99",
        "phase_shift_ms_p50",
        "phase_shift_ms_p99",
        "policy_ms_p50",
        "policy_ms_p99",
        "publish_ms_p50",
        "publish_ms_p99",
        "frame_age_ms_p50",
        "frame_age_ms_p99",
        "loop_jitter_ms_p99",
        "deadline_misses",
        "commands_sent",
        "command_gaps",
        "command_gap_ms_max",
        "command_put_errors",
        "driver_commands_received",
        "driver_commands_missed",
        "driver_commands_superseded",
        "telemetry_dropped",
        "runtime_rss_mib",
        "onnxruntime_tick_ms_p50",
        "onnxruntime_tick_ms_p99",
        "torch eager_tick_ms_p50",
        "torch eager_tick_ms_p99",
        "onnxruntime_speedup",
    ]
    names = list(results)
    print(f"{'metric':<28}" + "".join(f"{n:>20}" for n in names))
    for k in keys:
        row = ""
        for n in names:
            v = results[n].get(k)
            row += (
                f"{'-':>20}"
                if v is None
                else f"{v:>20.2f}"
                if isinstance(v, float)
                else f"{v!s:>20}"
            )
        print(f"{k:<28}{row}")
    if args.json:
        print(json.dumps({"minutes": args.minutes, "results": results}))


if __name__ == "__main__":
    main()
