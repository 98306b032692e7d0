"""The language grounding of ``civil-collect`` (``civil.dataset.language``) in a helper
process: its sentence-embedding model needs torch, and the recorder itself stays
torch-free. The model loads once per session (about 8 s), while the robot is set up.

The helper reads one JSON line per request, ``{"prompts": [...], "library": [[name,
category, rgba], ...]}``, and answers one line, ``{"relevant": [...]}`` or
``{"error": "..."}``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading


class GroundingError(RuntimeError):
    """The grounding helper failed or went away."""


class GroundingProcess:
    """Grounds prompts in a scenario's objects: ``ground(prompts, scenario)`` returns the
    names of the objects they refer to, as ``civil.sim_robot.collect``'s grounder does."""

    def __init__(self) -> None:
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "civil.record.grounding"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[str, ...]] = {}

    def __call__(self, prompts: list[str], scenario) -> tuple[str, ...]:
        library = [[o.name, o.category or o.shape, list(o.rgba)] for o in scenario.scene.objects]
        return self.ground_library(prompts, library)

    def ground_library(self, prompts: list[str], library: list[list]) -> tuple[str, ...]:
        """The names of the objects of ``library`` (``[[name, category, rgba], ...]``) the
        prompts refer to: a real scene's objects, from its calibration file."""
        request = json.dumps({"prompts": list(prompts), "library": library})
        if request in self._cache:
            return self._cache[request]
        with self._lock:
            assert self._proc.stdin is not None and self._proc.stdout is not None
            try:
                self._proc.stdin.write(request + "\n")
                self._proc.stdin.flush()
                line = self._proc.stdout.readline()
            except (BrokenPipeError, OSError):
                line = ""
        if not line:
            err = self._proc.stderr.read() if self._proc.stderr else ""
            tail = err.strip().splitlines()[-1:] or ["it exited"]
            raise GroundingError(f"the language grounding helper failed: {tail[0]}")
        answer = json.loads(line)
        if "error" in answer:
            raise GroundingError(f"language grounding: {answer['error']}")
        self._cache[request] = tuple(answer["relevant"])
        return self._cache[request]

    def close(self) -> None:
        if self._proc.poll() is None:
            if self._proc.stdin is not None:
                self._proc.stdin.close()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def main() -> int:
    from civil.dataset.language import Grounder, LibraryObject  # noqa: PLC0415

    grounder = Grounder()
    for line in sys.stdin:
        try:
            doc = json.loads(line)
            library = [LibraryObject(n, c, tuple(rgba)) for n, c, rgba in doc["library"]]
            relevant = grounder.relevant_objects(list(doc["prompts"]), library)
            answer = {"relevant": list(relevant)}
        except Exception as exc:  # every request gets its answer
            answer = {"error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(answer), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
