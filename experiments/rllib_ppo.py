"""RLlib's multi-agent PPO with one policy shared by every aircraft, on marl_sa's SeparationEnv (real BlueSky)
through RLlib's PettingZoo wrapper. It shows interoperability: the environment is usable by the trainer this
field already runs. It is not the paper's trainer (``python -m marl_sa.train`` is: its transformer policy, its
PPO): RLlib's default network sees the observation flattened, and nothing here is tuned.

    python experiments/rllib_ppo.py --iterations 20 --env-runners 2
    python experiments/rllib_ppo.py --address auto ...   # on a running Ray cluster (ray start --head)

Each env runner is a Ray actor with one SeparationEnv, so one BlueSky per process, as BlueSky requires: scale
with --env-runners, not with environments per runner.

RLlib's ``ParallelPettingZooEnv`` wrapper assumes that the agents of the first reset are every agent there will
ever be. Aircraft come and go here: an episode of the training sector spawns up to 20 of its 20 callsigns
(``possible_agents``), a few at a time, and removes each at its destination, its deadline or an NMAC. What
breaks, and what `SeparationRLlibEnv` (a subclass of the wrapper) changes:

1. The wrapper sets ``possible_agents`` to the agents flying at its first reset and builds the observation and
   action spaces for those alone. The first aircraft to spawn after them has no space: with the plain wrapper,
   the env runner died in the first iteration with ``KeyError: 'AC002'`` in RLlib's FlattenObservations
   connector (AC000 and AC001 were flying at the first reset). The adapter takes PettingZoo's own
   ``possible_agents`` and gives every one of them its space (``observation_spaces``, ``action_spaces``).
2. The wrapper ends the episode (``__all__``) when every agent in the step's dicts is terminated, or every one
   truncated. At the time limit, an aircraft removed in that last second is terminated while the others are
   truncated: neither "all" holds, RLlib steps again, and SeparationEnv refuses a step on a finished episode
   (tests/test_ray.py builds that second). The adapter ends the episode when SeparationEnv has no agent left
   (``agents`` empty): terminated if nobody was truncated, else truncated; the per-agent flags pass through
   as they are, so that PPO bootstraps the truncated aircraft.
3. ``agents`` stays the first reset's list; the adapter reads SeparationEnv's, which changes every second.

The observation is a Dict (ownship, intruders, mask) in metres and m/s: RLlib's default module needs it flat
(``FlattenObservations``) and on a common scale (``MeanStdFilter``), both env-to-module connectors.

``--json`` prints one JSON line at the end: per iteration, the env steps sampled, the mean episode return and
how many distinct aircraft (agents) have acted so far.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ENV_NAME = "marl_sa_separation"


def make_env(env_config: dict):
    """The env runners' environment: a SeparationEnv in the adapter. ``env_config``: case, max_episode_s, seed,
    workdir; each env runner draws its own episodes (``worker_index``)."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from marl_sa.envs.env import parallel_env
    from marl_sa.envs.types import EnvConfig

    class SeparationRLlibEnv(ParallelPettingZooEnv):
        """RLlib's PettingZoo wrapper for agents that join and leave (this module's docstring, 1 to 3)."""

        def __init__(self, env):
            super().__init__(env)
            self.possible_agents = list(env.possible_agents)
            self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
            self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}

        @property
        def agents(self):
            env = self.__dict__.get("par_env")  # MultiAgentEnv's constructor asks before the wrapper sets it
            return list(env.agents) if env is not None else []

        @agents.setter
        def agents(self, value):  # the wrapper's constructor assigns it: SeparationEnv's own list stands
            pass

        def step(self, action_dict):
            obs, rewards, terminated, truncated, infos = self.par_env.step(action_dict)
            over = not self.par_env.agents
            terminated["__all__"] = over and not any(truncated.values())
            truncated["__all__"] = over and any(truncated.values())
            return obs, rewards, terminated, truncated, infos

    config = EnvConfig(case=env_config["case"], max_episode_s=env_config["max_episode_s"])
    seed = int(env_config["seed"]) * 1000 + int(getattr(env_config, "worker_index", 0))
    return SeparationRLlibEnv(parallel_env(config=config, seed=seed, workdir=env_config["workdir"]))


def build_config(args):
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.connectors.env_to_module import FlattenObservations, MeanStdFilter
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    workdir = str(Path(args.bluesky_dir).resolve()) if args.bluesky_dir else None
    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=dict(case=args.case, max_episode_s=args.max_episode_s, seed=args.seed,
                                               workdir=workdir))
        .env_runners(num_env_runners=args.env_runners, num_envs_per_env_runner=1,
                     env_to_module_connector=lambda env, spaces=None, device=None: [
                         FlattenObservations(multi_agent=True), MeanStdFilter(multi_agent=True)])
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kwargs: "shared")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={"shared": RLModuleSpec()}))
        .training(train_batch_size_per_learner=args.batch, minibatch_size=min(128, args.batch), num_epochs=4,
                  lr=3e-4, gamma=0.99)
        .debugging(seed=args.seed)
    )


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python experiments/rllib_ppo.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=20, help="PPO iterations (algo.train() calls)")
    p.add_argument("--env-runners", type=int, default=1, help="env runner actors, one SeparationEnv each")
    p.add_argument("--batch", type=int, default=4000, help="agent steps per PPO update (train_batch_size_per_learner)")
    p.add_argument("--case", default="training", help="airspace case (training, a, b, c)")
    p.add_argument("--max-episode-s", type=float, default=None, metavar="S",
                   help="truncate episodes here (default: the plan's end + 1 h)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bluesky-dir", default=None, metavar="DIR", help="BlueSky workdir of the env runners")
    p.add_argument("--address", default=None, help="a Ray cluster to join (default: a local Ray on every core)")
    p.add_argument("--json", action="store_true", help="print the iterations as one JSON line at the end")
    args = p.parse_args(argv)
    if args.iterations < 1 or args.env_runners < 1 or args.batch < 1:
        p.error("--iterations, --env-runners and --batch must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import ray
    from ray.tune.registry import register_env

    if args.address is None:
        ray.init(address="local", num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=args.address, log_to_driver=False)
    try:
        register_env(ENV_NAME, make_env)
        algo = build_config(args).build_algo()
        iterations, agents = [], set()
        for i in range(args.iterations):
            result = algo.train()
            runners = result["env_runners"]
            agents |= set(runners.get("num_agent_steps_sampled_lifetime", {}))
            row = dict(iteration=i + 1, env_steps=int(runners.get("num_env_steps_sampled", 0)),
                       episode_return_mean=runners.get("episode_return_mean"), agents_seen=len(agents))
            iterations.append(row)
            print(f"iteration {row['iteration']}: {row['env_steps']} env steps, mean episode return "
                  f"{row['episode_return_mean']}, {row['agents_seen']} aircraft seen", file=sys.stderr, flush=True)
        algo.stop()
    finally:
        ray.shutdown()
    if args.json:
        print(json.dumps({"iterations": iterations}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
