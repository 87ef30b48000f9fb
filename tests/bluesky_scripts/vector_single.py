"""The single environments of tests/test_vector.py's row-for-row test: a SeparationEnv per seed of
``ARGS["seeds"]``, one after the other in this one process, stepped ``ARGS["n_steps"]`` with the rule actions and
reset when empty as a vector worker does; every step's rows saved to ``ARGS["out"]`` (an .npz)."""

from __future__ import annotations

import numpy as np

from marl_sa.envs.env import SeparationEnv
from marl_sa.envs.types import EnvConfig
from tests.bluesky_scripts.results import ARGS, print_now


def rule(cs, t):
    return (int(cs[2:]) + t) % 3


def record(arrays, k, t, env, episode, obs, extra=None):
    """Row ``t`` of env ``k``: its agents, episode number and observations (and ``extra`` arrays)."""
    agents = list(env.agents)
    arrays[f"{k}/{t}/callsigns"] = np.array(agents, dtype="U8")
    arrays[f"{k}/{t}/episode"] = np.array(episode)
    for key in ("ownship", "intruders", "mask"):
        shape = env.observation_space("AC000")[key].shape
        arrays[f"{k}/{t}/{key}"] = np.stack([obs[a][key] for a in agents]) if agents else np.zeros((0, *shape))
    for key, value in (extra or {}).items():
        arrays[f"{k}/{t}/{key}"] = value


def main():
    arrays = {}
    for k, seed in enumerate(ARGS["seeds"]):
        # One BlueSky for both, one after the other: each env is reset (with its seed), which clears the sky.
        env = SeparationEnv(EnvConfig(max_episode_s=ARGS["max_episode_s"]), seed=seed, workdir=ARGS["workdir"])
        obs, _ = env.reset(seed=seed)
        episode = 0
        record(arrays, k, 0, env, episode, obs)
        for t in range(ARGS["n_steps"]):
            acting = list(env.agents)
            obs, rew, term, trunc, info = env.step({a: rule(a, t) for a in acting})
            extra = dict(rewards=np.array([rew[a] for a in acting]), terminated=np.array([term[a] for a in acting]),
                         truncated=np.array([trunc[a] for a in acting]))
            truncated_agents = [a for a in acting if trunc[a]]
            if truncated_agents:
                extra["final_callsigns"] = np.array(truncated_agents, dtype="U8")
                extra["final_ownship"] = np.stack([obs[a]["ownship"] for a in truncated_agents])
                extra["final_intruders"] = np.stack([obs[a]["intruders"] for a in truncated_agents])
                extra["final_mask"] = np.stack([obs[a]["mask"] for a in truncated_agents])
            if not env.agents:  # what the vector worker does: the next episode at once, the env's own stream
                obs, _ = env.reset()
                episode += 1
            record(arrays, k, t + 1, env, episode, obs, extra)
        env.close()  # one live SeparationEnv per process: the next seed's env after this one
    np.savez(ARGS["out"], **arrays)
    print_now(dict(ok=True))


if __name__ == "__main__":
    main()
