"""Real-time scheduling for the runtime's command stream (the controller thread).

A thread at normal priority on a loaded machine can go unscheduled for longer than a
command's time-to-live (measured: 57-68 ms gaps in the runtime's 250 Hz command stream
beside two trainings on 2 cores, 24 ms at ``SCHED_FIFO``; docs/decisions.md), and the
safety contract then stops the arm. So that thread asks Linux for ``SCHED_FIFO`` at a
modest priority, as libfranka's control thread does, and carries on at normal priority
where the process may not (no ``CAP_SYS_NICE`` nor an ``rtprio`` limit:
docs/real-robot.md). A thread that can run without sleeping (the simulator's physics loop
catching up) must not ask: it starves the process's other threads (docs/decisions.md).
``SCHED_RESET_ON_FORK`` keeps the priority from passing to a child process.
"""

from __future__ import annotations

import os

# Below the kernel's threaded interrupt handlers (50) and libfranka's control thread.
CONTROL_PRIORITY = 40


def request_realtime(priority: int = CONTROL_PRIORITY) -> bool:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority``; True if it now is,
    False where the system refuses it (then the thread keeps its normal priority)."""
    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return False  # not Linux
    policy |= getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))  # 0: this thread
    except OSError:  # EPERM without the privilege, EINVAL where the priority is refused
        return False
    return True
