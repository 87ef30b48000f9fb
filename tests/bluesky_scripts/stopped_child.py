"""A parent whose forked child arms `die_with_parent` and then stops itself (SIGSTOP: deaf to pipes, ended by
nothing but SIGKILL); the parent prints ``CHILD <pid>`` and sleeps. tests/test_vector.py kills the parent and checks
that the child dies with it. No BlueSky."""

from __future__ import annotations

import os
import signal
import time

from marl_sa.procs import die_with_parent


def main():
    parent = os.getpid()
    read, write = os.pipe()
    child = os.fork()
    if child == 0:
        die_with_parent(parent)
        os.write(write, b"x")
        os.kill(os.getpid(), signal.SIGSTOP)  # deaf from here on: no pipe read, no EOF noticed
        os._exit(0)
    os.read(read, 1)
    print("CHILD", child, flush=True)
    time.sleep(600)


if __name__ == "__main__":
    main()
