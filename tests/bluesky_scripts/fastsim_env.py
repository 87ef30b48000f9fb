"""The BlueSky side of tests/test_fastsim.py's `compare_with_bluesky`: one SeparationEnv episode (worker seed, plan,
advisory table and rules from ARGS), every step recorded by `Recorder` into ``ARGS["out"]/bluesky.npz``.

A process of its own: the SeparationEnv must be the first simulation of its process, so no `harness` here.
"""

from __future__ import annotations

import time

import numpy as np

from marl_sa.core.episode import EpisodeRules
from marl_sa.envs.env import SeparationEnv
from marl_sa.envs.types import EnvConfig
from tests.bluesky_scripts.recorder import Recorder, plan_from_json
from tests.bluesky_scripts.results import ARGS, emit, run_sections


def main():
    config = EnvConfig(case=ARGS["case"], rules=EpisodeRules(**ARGS["controller"]))
    table = np.load(ARGS["table"])
    env = SeparationEnv(config, seed=ARGS["worker_seed"], workdir=ARGS["workdir"])
    rec = Recorder()
    rec.watch(env.tracker)
    plan = plan_from_json(ARGS["plan"]) if ARGS["plan"] else None
    t_wall = time.perf_counter()
    env.reset(seed=ARGS["worker_seed"], options={"plan": plan} if plan else None)
    rec.state(env._sim.snapshot())
    rec.features(env.tick.callsigns, env.tick.ownship, env.tick.intruders, env.tick.mask)
    episode = None
    while len(rec.steps) < ARGS["max_steps"]:
        t, acting = env.tick.time_s, env.tick.callsigns
        out = env.step_arrays(table[[int(cs[2:]) for cs in acting], int(t)])
        rec.step(t, acting, out.rewards, out.terminated, out.truncated)
        if out.done:
            episode = out.episode
            break
        rec.state(env._sim.snapshot())
        rec.features(out.tick.callsigns, out.tick.ownship, out.tick.intruders, out.tick.mask)
    env.close()
    np.savez(ARGS["out"] + "/bluesky.npz", **rec.arrays())
    emit(episode=episode, wall_s=time.perf_counter() - t_wall)


if __name__ == "__main__":
    run_sections({"main": main})
