"""Worker processes that die with their parent.

A worker of the evaluation or of the training vector env runs BlueSky at full speed. If its parent is
killed (SIGKILL, the OOM killer, a closed terminal), nothing tells the worker, which would otherwise run
its episode to the end with PPID 1. `die_with_parent` arms two guards at the top of a worker: Linux's
parent-death signal (immediate, but tied to the thread that started the worker) and a watchdog thread that
polls the parent's PID (any POSIX system, within ``poll_s``).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """Exit this process as soon as ``parent_pid`` is no longer its parent (the parent died)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="marl-sa-lifeline", daemon=True).start()


def clip(text: object, n: int = 120) -> str:
    """``text`` on one line (its lines joined by " / "), cut to ``n`` characters: a failure as a row or message
    tells it."""
    text = " / ".join(s.strip() for s in str(text).splitlines() if s.strip())
    return text if len(text) <= n else text[: n - 3] + "..."
