"""BlueSky for a test program: importing this module starts it, detached in ``ARGS["workdir"]`` with the plugins
``ARGS["plugins"]`` loaded (MARLSA by default), and gives the helpers below. Import it only from a program run as
its own process (conftest's `run_bluesky`), never from a test module.
"""

from __future__ import annotations

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core.episode import EpisodeRules
from marl_sa.deploy import advisor
from tests.bluesky_scripts.results import ARGS, emit, run_sections

__all__ = ["ARGS", "BS", "FT", "HOST", "KT", "NM", "SIM", "Fixed", "command", "emit", "run_sections", "run_until",
           "start", "step"]

SIM = sim.Simulation(ARGS["workdir"], plugins=ARGS["plugins"])
BS = SIM.bs
HOST = advisor.current_host()
KT, FT, NM = 1852.0 / 3600.0, 0.3048, 1852.0


def command(line: str) -> str:
    """Run one stack command now and return what BlueSky echoed for it."""
    sim.take_messages()
    sim.stack(line)
    BS.stack.process()
    return "\n".join(sim.take_messages())


def step(n: int = 1) -> None:
    for _ in range(n):
        BS.sim.step()


def run_until(t_s: float) -> None:
    while BS.sim.simt < t_s - 1e-9:
        BS.sim.step()


def start(dt_s: float = 1.0, seed: int = 0) -> None:
    """A fresh episode: BlueSky reset, DT, the clock running (stack commands apply at the next step),
    and MARLSA as loaded: advisories off, policy none, default settings."""
    HOST.enabled, HOST.advisor, HOST.cfg = False, advisor.NoAdvisor(), EpisodeRules()
    SIM.reset(seed, sim.SimSettings(dt_s=dt_s))
    sim.take_messages()


class Fixed(advisor.Advisor):
    """A stub policy: the same action for every aircraft, every second."""

    needs_features = False

    def __init__(self, action):
        self.action = action
        self.name = f"fixed-{action}"

    def actions(self, tick):
        return np.full(len(tick.callsigns), self.action, dtype=np.int64)
