"""tests/test_ray.py's RLlib time limit: experiments/rllib_ppo.py's env (``ARGS["experiments"]`` on sys.path) run to
its limit ``ARGS["limit_s"]`` with every aircraft holding; how the last step flagged each agent, and ``__all__``."""

from __future__ import annotations

import sys

from tests.bluesky_scripts.results import ARGS, emit, run_sections


def main():
    sys.path.insert(0, ARGS["experiments"])
    from rllib_ppo import make_env

    env = make_env(dict(case="training", max_episode_s=ARGS["limit_s"], seed=0, workdir=ARGS["workdir"]))
    assert env.possible_agents == env.par_env.possible_agents
    spaces = sorted(env.observation_spaces) == sorted(env.action_spaces) == sorted(env.possible_agents)
    obs, _ = env.reset(seed=0)
    while True:
        obs, rewards, terminated, truncated, infos = env.step({a: 1 for a in env.agents})
        if terminated["__all__"] or truncated["__all__"]:
            break
    flags = {a: (terminated[a], truncated[a]) for a in terminated if a != "__all__"}
    plain = all(terminated[a] for a in flags) or all(truncated[a] for a in flags)
    emit(flags=flags, all=[terminated["__all__"], truncated["__all__"]], plain=plain, spaces=spaces,
         agents=env.agents)


if __name__ == "__main__":
    run_sections({"main": main})
