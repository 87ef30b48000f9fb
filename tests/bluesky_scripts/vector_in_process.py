"""tests/test_vector.py's in-process environment: a VectorEnv whose environment 0 runs in this process, stepped
``ARGS["n_steps"]`` with the rule actions (every batch saved to ``ARGS["out"]``), then what it refuses: a second
simulation while it holds BlueSky, a step after a failure, an in-process env where BlueSky was shared before."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from marl_sa.adapter import sim
from marl_sa.adapter.sim import BlueSkyError
from marl_sa.envs.env import SeparationEnv
from marl_sa.envs.types import EnvConfig, WorkerError
from marl_sa.envs.vector import VectorEnv
from tests.bluesky_scripts.results import ARGS, print_now


def rule(callsigns, t):
    return np.array([(int(cs[2:]) + t) % 3 for cs in callsigns], dtype=np.int64)


def refused(make):
    try:
        make()
    except BlueSkyError as exc:
        return str(exc)
    return None


def main():
    config = EnvConfig(max_episode_s=ARGS["max_episode_s"])
    vec = VectorEnv(2, seed=2024, config=config, workdir=ARGS["workdir"], in_process=True)
    n_pids = len(vec.pids)
    arrays = {}
    batch = vec.reset()

    def record(t, b, out=None):
        for key in ("ownship", "intruders", "mask", "env_index", "episode"):
            arrays[f"{t}/{key}"] = getattr(b, key)
        arrays[f"{t}/callsigns"] = np.array(b.callsigns, dtype="U8")
        if out is not None:
            for key in ("rewards", "terminated", "truncated"):
                arrays[f"{t}/{key}"] = getattr(out, key)
            arrays[f"{t}/final_callsigns"] = np.array(out.final.callsigns, dtype="U8")
            for key in ("ownship", "intruders", "mask", "env_index", "episode"):
                arrays[f"{t}/final_{key}"] = getattr(out.final, key)
            arrays[f"{t}/episodes"] = np.array([(e["env"], e["episode"]) for e in out.episodes]).reshape(-1, 2)

    record(0, batch)
    for t in range(ARGS["n_steps"]):
        out = vec.step(rule(batch.callsigns, t))
        batch = out.batch
        record(t + 1, batch, out)
    while_held = refused(lambda: SeparationEnv(config, seed=0, workdir=ARGS["workdir"]))
    vec.close()
    again = VectorEnv(1, seed=5, config=config, workdir=ARGS["workdir"], in_process=True)  # released by close
    b = again.reset()

    def boom(actions):
        raise RuntimeError("boom in the in-process env")

    again._local.env.step_arrays = boom
    try:
        again.step(np.ones(len(b.callsigns), np.int64))
        failure = None
    except WorkerError as exc:
        failure = str(exc)
    try:
        again.step(np.ones(len(b.callsigns), np.int64))
        refused_after = None
    except WorkerError as exc:
        refused_after = str(exc)
    again.close()
    sim.Simulation(ARGS["workdir"], plugins=())  # shared from now on, as an evaluation worker's is
    after_shared = refused(lambda: VectorEnv(2, seed=1, config=config, workdir=ARGS["workdir"], in_process=True))
    np.savez(ARGS["out"], **arrays)
    print_now(dict(n_pids=n_pids, while_held=while_held, failure=failure, refused_after=refused_after,
                   after_shared=after_shared, children=len(mp.active_children())))


if __name__ == "__main__":
    main()
