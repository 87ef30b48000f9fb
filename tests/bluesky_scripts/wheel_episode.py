"""tests/test_wheel.py's episode: a SeparationEnv from the installed wheel, 30 steps of action 1 in the folder it
runs in; prints where the plugins were found. ``sys.argv[1]`` is the wheel's target folder, which marl_sa must
come from. Run by path with ``python -P`` and the target alone on PYTHONPATH: it imports nothing from this
repository, and neither this folder nor the checkout is on its path."""

from __future__ import annotations

import sys

import marl_sa
import marl_sa.adapter.sim as sim
from marl_sa.envs.env import SeparationEnv

target = sys.argv[1]
assert marl_sa.__file__.startswith(target), marl_sa.__file__
env = SeparationEnv()
obs, info = env.reset(seed=0)
for _ in range(30):
    obs, rewards, terminated, truncated, info = env.step({a: 1 for a in env.agents})
print("plugins", sim.PLUGIN_DIR, "agents", len(env.agents))
