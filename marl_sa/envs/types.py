"""What the environments share with the fast backend, below all of them: the environment's config and the
batches a vector environment hands the trainer.

``Batch`` rows are every agent of every environment (ownship ``[B, OWNSHIP_DIM]``, intruders
``[B, K, INTRUDER_DIM]``, mask ``[B, K]``; :mod:`marl_sa.core.obs_spec`); ``VecStep`` is one lockstep second
of all of them (:mod:`marl_sa.envs.vector`, :mod:`marl_sa.envs.fastsim`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core import airspace
from marl_sa.core.engine import EpisodeRules


@dataclass(frozen=True)
class EnvConfig:
    """An environment's episode generator and limits."""

    case: str = "training"  # any airspace case: training, a, b, c
    max_episode_s: float | None = None  # truncate here; None: engine.episode_limit_s, the plan's end + 1 h
    rules: EpisodeRules = field(default_factory=EpisodeRules)
    settings: sim.SimSettings = field(default_factory=sim.SimSettings)
    # Fly this episode at every reset instead of drawing one from the case (a benchmark, a fixed scenario);
    # its callsigns must be among the case's possible agents. reset(options={"plan": ...}) overrides it.
    plan: airspace.EpisodePlan | None = None

    def __post_init__(self):
        # Checked here, in the caller's process, rather than in a vector worker after BlueSky's start.
        if self.case not in airspace.CASES:
            raise ValueError(f"unknown case {self.case!r}: expected one of {', '.join(airspace.CASES)}")
        if self.max_episode_s is not None and not self.max_episode_s > 0:
            raise ValueError(f"max_episode_s must be > 0 (or None), got {self.max_episode_s}")
        if self.plan is not None:
            check_plan(self.plan, self.case)


def check_plan(plan: airspace.EpisodePlan, case: str) -> None:
    """Raise ValueError unless ``plan``'s callsigns are unique and among ``case``'s possible agents."""
    possible = airspace.possible_callsigns(case)
    callsigns = plan.callsigns
    if len(set(callsigns)) != len(callsigns) or not set(callsigns) <= set(possible):
        raise ValueError(f"plan callsigns must be unique and among the possible agents of case {case!r} "
                         f"({possible[0]}..{possible[-1]}); got {list(callsigns)}")


class WorkerError(RuntimeError):
    """A worker died or failed; the message names it and says why."""


class Batch(NamedTuple):
    ownship: np.ndarray  # [B, OWNSHIP_DIM] float32 (marl_sa.core.obs_spec's columns)
    intruders: np.ndarray  # [B, K, INTRUDER_DIM] float32
    mask: np.ndarray  # [B, K] bool, True = real intruder
    env_index: np.ndarray  # [B] int64
    episode: np.ndarray  # [B] int64, episode counter of that environment
    callsigns: list[str]  # [B]

    @property
    def n_intruders(self) -> np.ndarray:
        return self.mask.sum(axis=1)


class VecStep(NamedTuple):
    rewards: np.ndarray  # [B_prev], for the rows of the batch that acted
    terminated: np.ndarray  # [B_prev] bool
    truncated: np.ndarray  # [B_prev] bool
    batch: Batch  # the rows that act next
    episodes: list[dict]  # metrics of the episodes that ended in this step (with "env" and "episode")
    # The last observation of every truncated row, to bootstrap from: one row per True in ``truncated``,
    # in the same order, with the env, episode and callsign it had in the previous batch (VectorEnv always
    # gives a Batch, with no rows in most steps).
    final: Batch | None = None
    # [B_prev] bool: the row's aircraft was in an NMAC in the second it acted for (the episode engine's event, in
    # the metrics' zones): what the trainer counts NMACs by.
    nmac: np.ndarray | None = None
