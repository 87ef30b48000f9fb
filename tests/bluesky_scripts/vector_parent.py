"""A parent of two VectorEnv workers that prints their pids (``PIDS ...``) and sleeps: tests/test_vector.py kills
it and checks that the workers exit on their own."""

from __future__ import annotations

import time

from marl_sa.envs.vector import VectorEnv
from tests.bluesky_scripts.results import ARGS

if __name__ == "__main__":
    vec = VectorEnv(2, seed=1, workdir=ARGS["workdir"])
    vec.reset()
    print("PIDS", *vec.pids, flush=True)
    time.sleep(600)
