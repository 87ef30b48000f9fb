"""Worker processes die with their parent (marl_sa.procs), tested with real processes and SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import REPO


def alive(pid: int) -> bool:
    """Running, not a zombie (a killed process stays in the table until its new parent reaps it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):  # gone, or a stat line cut short as it went
        return False
    return state != "Z"


def gone_within(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive(pid):
            return True
        time.sleep(0.05)
    return not alive(pid)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table in /proc")
@pytest.mark.parametrize("armed", [True, False], ids=["die_with_parent", "unarmed"])
def test_a_worker_dies_when_its_parent_is_killed(armed):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    parent = subprocess.Popen([sys.executable, "-m", "tests.bluesky_scripts.procs_parent",
                               json.dumps({"armed": armed})], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
    child = int(parent.stdout.readline())
    try:
        time.sleep(0.5)  # the child is past die_with_parent
        assert alive(child)
        parent.kill()
        parent.wait()
        # The unarmed child is the control: it outlives its parent, so the test can see the difference.
        assert gone_within(child, 3.0) is armed
    finally:
        if alive(child):
            os.kill(child, signal.SIGKILL)
