"""tests/test_procs.py's parent: it spawns one child that sleeps, armed with `die_with_parent` when
``ARGS["armed"]``, prints the child's pid and sleeps; the test kills it and watches the child. No BlueSky."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

from marl_sa.procs import die_with_parent
from tests.bluesky_scripts.results import ARGS


def child(parent_pid, armed):
    if armed:
        die_with_parent(parent_pid, poll_s=0.2)
    time.sleep(600)


if __name__ == "__main__":  # the spawned child imports this module again, as its main module
    p = mp.get_context("spawn").Process(target=child, args=(os.getpid(), ARGS["armed"]))
    p.start()
    print(p.pid, flush=True)
    time.sleep(600)
