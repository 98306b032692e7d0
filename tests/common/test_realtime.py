"""The real-time request: it says truly whether the thread got SCHED_FIFO, it touches only
the calling thread, and a process started from that thread runs at normal priority."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from civil.common.realtime import request_realtime

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")


def is_realtime() -> bool:
    """Whether the calling thread runs under ``SCHED_FIFO`` or ``SCHED_RR``."""
    policy = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
    return policy in (os.SCHED_FIFO, os.SCHED_RR)


def _in_thread(fn):
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(fn()))
    t.start()
    t.join(10)
    return out


def test_the_request_reports_what_the_thread_got_and_no_child_inherits_it() -> None:
    def body() -> dict:
        granted = request_realtime()
        child = subprocess.run(
            [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        return {"granted": granted, "is_rt": is_realtime(), "child": int(child.stdout)}

    got = _in_thread(body)
    assert got["granted"] == got["is_rt"]
    assert got["child"] == os.SCHED_OTHER  # SCHED_RESET_ON_FORK
    assert not is_realtime()  # this (the calling) thread kept its priority


def test_a_refused_priority_leaves_the_thread_as_it_was() -> None:
    got = _in_thread(lambda: {"granted": request_realtime(1000), "is_rt": is_realtime()})
    assert got == {"granted": False, "is_rt": False}
