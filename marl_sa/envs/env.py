"""The multi-agent environment: a PettingZoo ``ParallelEnv`` over one BlueSky simulation.

One step is one simulated second. Agents are callsigns: an aircraft joins ``agents`` in the second it
appears and leaves when the episode tracker removes it (destination, expected arrival + 20 min, NMAC):
``terminations``. The episode time limit gives ``truncations`` instead, so that PPO can bootstrap it.
An episode ends when every aircraft is gone and no spawn is left; seconds in which the sky is empty
between two spawns carry no agent and are skipped inside one ``step``.

``possible_agents`` is fixed: every callsign the case can spawn (PettingZoo: it does not change on reset);
an episode spawns some of them. Aircraft that leave get a zero observation in the step they leave (it is
never bootstrapped from); at the time limit the aircraft still flying are truncated with their real last
observation, for bootstrapping, and a flight that would spawn in that last second never appears.

A flight is spawned at its planned time unless an aircraft is within ``engine.SPAWN_CLEARANCE_M`` of its spawn
point (one that hovers there: the plans keep nominal traffic 1 NM apart, see ``marl_sa.core.airspace``); it then
waits, second by second, until the point is clear (`engine.clear_to_spawn`).

State extraction, removals, rewards, the spawn clearance and the time limit are the episode engine's
(:mod:`marl_sa.core.engine`, through the MARLSA plugin's own :class:`marl_sa.core.episode.EpisodeTracker`, the
fast backend's too), the simulation is driven through :mod:`marl_sa.adapter.sim`: the environment adds the
episode generator and the PettingZoo bookkeeping, nothing else.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from marl_sa.adapter import sim
from marl_sa.core import airspace
from marl_sa.core.engine import SPAWN_EPS_S, clear_to_spawn, episode_limit_s
from marl_sa.core.episode import EpisodeTracker, Tick
from marl_sa.core.obs_spec import INTRUDER_DIM, OWNSHIP_DIM
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import KT_TO_MPS, NM_TO_M
from marl_sa.envs.types import EnvConfig, check_plan

N_ACTIONS = 3
def max_aircraft(case: str) -> int:
    return airspace.MAX_AIRCRAFT[case]


class StepOut(NamedTuple):
    tick: Tick  # the agents that act next and their features; at the time limit, the truncated ones' last
    rewards: np.ndarray  # per agent that acted, in its row order
    terminated: np.ndarray
    truncated: np.ndarray
    nmac: np.ndarray  # per agent that acted: in an NMAC in the second it acted for
    removed: dict[str, str]
    truncate: bool  # the episode hit its time limit
    done: bool  # no agent left: the episode is over
    episode: dict | None  # the episode's metrics when done


class SeparationEnv(ParallelEnv):
    """Aircraft separation by speed advisories, one agent per aircraft, on the real BlueSky.

    ``config`` picks the airspace case and limits; ``seed`` seeds the episode generator (None: fresh
    entropy); ``workdir`` is BlueSky's working folder (navdata cache, output). ``reset(seed=s)`` replays
    an episode exactly; ``reset(options={"plan": plan})`` (or ``EnvConfig(plan=...)``) flies a given
    :class:`marl_sa.core.airspace.EpisodePlan` whose callsigns are among ``possible_agents``.
    """

    metadata = {"name": "marl_sa_separation_v0", "render_modes": ["rgb_array"]}

    def __init__(self, config: EnvConfig | None = None, seed: int | None = None, workdir=None, *,
                 hold: str | None = None, render_mode: str | None = None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: one of None, {', '.join(self.metadata['render_modes'])}")
        self.render_mode = render_mode
        self._track: list[tuple] = []  # (time_s, callsign, east_m, north_m, alt_m, cas_mps) a second, to render
        self.config = config or EnvConfig()
        # The plugin's episode tracker runs here in-process (self.tracker); the plugin itself is not loaded,
        # or its own timed function would extract and remove a second time.
        self.tracker = EpisodeTracker(self.config.rules)
        self._rng = np.random.default_rng(seed)
        self.max_aircraft = max_aircraft(self.config.case)
        self.max_intruders = self.max_aircraft - 1
        self.possible_agents = list(airspace.possible_callsigns(self.config.case))
        self.agents: list[str] = []
        self.plan = None
        self.tick: Tick | None = None
        self._pending: list = []
        self._limit_s = math.inf
        self._snap: Snapshot | None = None  # the last second's snapshot, and what it removed
        self._snap_removed: dict[str, str] = {}
        big = np.float32(1e7)  # features are in m and m/s; nothing in a 30 NM sector comes near this
        self._obs_space = gymnasium.spaces.Dict({
            "ownship": gymnasium.spaces.Box(-big, big, (OWNSHIP_DIM,), np.float32),
            "intruders": gymnasium.spaces.Box(-big, big, (self.max_intruders, INTRUDER_DIM), np.float32),
            "mask": gymnasium.spaces.MultiBinary(self.max_intruders),
        })
        self._act_space = gymnasium.spaces.Discrete(N_ACTIONS)
        # Last, so that no error after it can leave a hold taken. A process has one BlueSky: this env has it to
        # itself until close(), and a second env beside it is refused rather than silently fed the same sky.
        self._sim = sim.Simulation(workdir, plugins=(), hold=hold or "a SeparationEnv")

    def observation_space(self, agent):
        return self._obs_space  # one object for every agent and call, as PettingZoo requires

    def action_space(self, agent):
        return self._act_space

    # --- episode ----------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        plan = options.get("plan") if options else None
        episode_seed = int(self._rng.integers(2**31))
        if plan is not None:
            check_plan(plan, self.config.case)
        elif self.config.plan is not None:
            plan = self.config.plan
        else:
            plan = airspace.generate(self.config.case, np.random.default_rng(episode_seed), seed=episode_seed)
        self.plan = plan
        self._pending = list(plan.flights)  # in spawn order
        self._limit_s = episode_limit_s(plan, self.config.max_episode_s, self.config.rules.eta_buffer_s)
        self._sim.reset(episode_seed, self.config.settings, plan.centre_lat_deg, plan.centre_lon_deg)
        self.tracker.reset()
        self._snap, self._snap_removed = None, {}
        self._track = []
        self.agents = []
        _, tick = self._advance()
        self.agents = list(tick.callsigns)
        return self._observations(tick), {a: {} for a in self.agents}

    def step(self, actions: dict[str, int]):
        if self.tick is None or not self.agents:
            raise RuntimeError("step() called on a finished episode or before reset(): call reset() first")
        acting = self.tick.callsigns
        missing = [a for a in acting if a not in actions]
        if missing:
            raise KeyError(f"no action for agents {missing}")
        acts = np.fromiter((int(actions[a]) for a in acting), dtype=np.int64, count=len(acting))
        out = self.step_arrays(acts)
        rewards = dict(zip(acting, out.rewards.tolist(), strict=True))
        terminations = dict(zip(acting, out.terminated.tolist(), strict=True))
        truncations = dict(zip(acting, out.truncated.tolist(), strict=True))
        for a in out.tick.callsigns:  # aircraft that appeared this step (none at the time limit)
            if a not in terminations:
                rewards[a] = 0.0
                terminations[a] = False
                truncations[a] = False
        obs = self._observations(out.tick, extra=acting)
        infos = {a: {} for a in terminations}
        for a, cause in out.removed.items():
            if a in infos:
                infos[a]["removed"] = cause
        if out.done:
            for a in infos:
                infos[a]["episode"] = out.episode
        return obs, rewards, terminations, truncations, infos

    def step_arrays(self, actions: np.ndarray) -> StepOut:
        """The step without PettingZoo's dicts (the vector workers use this): ``actions`` are in the row
        order of ``self.tick.callsigns``; rewards and flags come back in the same order."""
        if self.tick is None or not self.agents:
            raise RuntimeError("step called on a finished episode or before reset(): call reset() first")
        acting = self.tick.callsigns
        sim.set_cas_targets(acting, self.tracker.cas_targets(self.tick, actions))
        first, last = self._advance()
        truncate = bool(last.time_s >= self._limit_s)
        removed = first.removed if last is first else {**first.removed, **last.removed}
        n = len(acting)
        if first.callsigns == acting and not first.removed:  # most seconds: the same aircraft, in the same rows
            rewards = np.fromiter(first.rewards.values(), dtype=np.float64, count=n)
        else:
            rewards = np.fromiter((first.rewards.get(a, 0.0) for a in acting), dtype=np.float64, count=n)
        terminated = (np.fromiter((a in removed for a in acting), dtype=bool, count=n) if removed
                      else np.zeros(n, dtype=bool))
        in_nmac = {cs for pair in first.events.nmac_pairs for cs in pair}
        nmac = (np.fromiter((a in in_nmac for a in acting), dtype=bool, count=n) if in_nmac
                else np.zeros(n, dtype=bool))
        truncated = ~terminated & truncate
        if truncate:
            # The time limit ends the episode: what still flies leaves the sky, and the tick keeps the
            # truncated agents' last observation (a flight that spawned in this second never was an agent).
            if last.callsigns:
                sim.delete(last.callsigns)
            was_acting = set(acting)
            last = _rows(last, np.fromiter((cs in was_acting for cs in last.callsigns), dtype=bool,
                                           count=len(last.callsigns)))
            self.tick = last
            self.agents = []
        else:
            self.agents = list(last.callsigns)
        done = not self.agents
        return StepOut(last, rewards, terminated, truncated, nmac, removed, truncate, done,
                       self.tracker.summary() if done else None)

    def _advance(self) -> tuple[Tick, Tick]:
        """Step one second; then, while the sky is empty and spawns remain, on to the next spawn.

        Returns the tick of the first second (rewards and removals of the agents that acted) and of
        the last (the agents that act next)."""
        first = None
        while True:
            self._spawn_due()
            self._sim.step()
            snap = self._sim.snapshot()
            tick = self.tracker.update(snap, with_reward=True, route_remaining_m=sim.route_remaining_m)
            if tick.removed:
                sim.delete(tick.removed)
            self._snap, self._snap_removed = snap, tick.removed
            if self.render_mode is not None:
                self._track += zip([snap.time_s] * snap.n, snap.callsigns, snap.pos_m[:, 0], snap.pos_m[:, 1],
                                   snap.alt_m, snap.cas_mps, strict=True)
            if first is None:
                first = tick
            if tick.callsigns or not self._pending or snap.time_s >= self._limit_s:
                break
        self.tick = tick
        return first, tick

    def render(self):
        """``render_mode="rgb_array"``: the episode so far as the evaluation's picture (marl_sa.plots), (H, W, 3)
        uint8: every track coloured by CAS, the stretches in loss of separation, the closest approach."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: make the env with render_mode='rgb_array'")
            return None
        from marl_sa import plots  # matplotlib only for those who render

        rows = sorted(self._track, key=lambda r: (r[0], r[1]))
        cols = list(zip(*rows, strict=True)) if rows else [[] for _ in range(6)]
        plan = self.plan
        ep = plots.Episode(
            time_s=np.asarray(cols[0], float), callsign=np.asarray(cols[1], str),
            east_nm=np.asarray(cols[2], float) / NM_TO_M, north_nm=np.asarray(cols[3], float) / NM_TO_M,
            alt_m=np.asarray(cols[4], float), cas_kt=np.asarray(cols[5], float) / KT_TO_MPS,
            routes_nm=[np.asarray(r) / NM_TO_M for r in plan.routes] if plan is not None else [],
            sector_radius_nm=airspace.SECTOR_RADIUS_M / NM_TO_M,
            meta={"case": self.config.case, "status": f"t = {self._sim.time_s():.0f} s, {len(self.agents)} aircraft "
                  "flying"})
        return plots.episode_rgb(ep, "SeparationEnv", "chosen by the caller")

    def close(self):
        # BlueSky lives as long as the process; a SeparationEnv made after close() reuses the simulation.
        self._sim.release()


    # --- internals --------------------------------------------------------------------------------------
    def _spawn_due(self) -> None:
        pending = self._pending
        now = self._sim.time_s()
        if not pending or pending[0].spawn_time_s > now + SPAWN_EPS_S:
            return
        i = 0
        while i < len(pending) and pending[i].spawn_time_s <= now + SPAWN_EPS_S:
            i += 1
        due = pending[:i]
        go = clear_to_spawn(np.array([f.waypoints_m[0] for f in due]), self._sky_positions_m())
        for f, spawn in zip(due, go.tolist(), strict=True):
            if spawn:
                sim.stack(*airspace.flight_commands(self.plan, f))
        # the ones that wait, still in spawn order: a flight only ever waits behind earlier ones
        self._pending = [f for f, spawn in zip(due, go.tolist(), strict=True) if not spawn] + pending[i:]

    def _sky_positions_m(self) -> np.ndarray:
        """(M, 2) east/north of the aircraft in the sky now (the last snapshot less what it removed)."""
        snap, removed = self._snap, self._snap_removed
        if snap is None or snap.n == 0:
            return np.zeros((0, 2))
        if not removed:
            return snap.pos_m
        keep = np.fromiter((cs not in removed for cs in snap.callsigns), dtype=bool, count=snap.n)
        return snap.pos_m[keep]

    def _observations(self, tick: Tick, extra=()) -> dict:
        n, k = tick.intruders.shape[:2]
        if k > self.max_intruders:
            raise RuntimeError(f"{k} intruders seen, more than the {self.max_intruders} the space holds")
        # One padded block for all agents; each agent's observation is a view of its row.
        own = np.asarray(tick.ownship, dtype=np.float32)
        intr = np.zeros((n, self.max_intruders, INTRUDER_DIM), np.float32)
        intr[:, :k] = tick.intruders
        mask = np.zeros((n, self.max_intruders), np.int8)
        mask[:, :k] = tick.mask
        obs = {a: {"ownship": own[row], "intruders": intr[row], "mask": mask[row]}
               for row, a in enumerate(tick.callsigns)}
        for a in extra:  # agents that just left get a zero observation (never bootstrapped from)
            if a not in obs:
                obs[a] = {"ownship": np.zeros(OWNSHIP_DIM, np.float32),
                          "intruders": np.zeros((self.max_intruders, INTRUDER_DIM), np.float32),
                          "mask": np.zeros(self.max_intruders, np.int8)}
        return obs


def _rows(tick: Tick, keep: np.ndarray) -> Tick:
    """The tick restricted to the rows where ``keep`` is True (removals, rewards and events unchanged)."""
    if keep.all():
        return tick
    return dataclasses.replace(
        tick,
        callsigns=tuple(cs for cs, k in zip(tick.callsigns, keep, strict=True) if k),
        ownship=tick.ownship[keep],
        intruders=tick.intruders[keep],
        mask=tick.mask[keep],
        cas_mps=tick.cas_mps[keep],
        desired_cas_mps=tick.desired_cas_mps[keep],
        vmin_mps=tick.vmin_mps[keep],
        vmax_mps=tick.vmax_mps[keep],
    )


def parallel_env(**kwargs) -> SeparationEnv:
    """PettingZoo's factory convention: ``marl_sa.envs.env.parallel_env(render_mode="rgb_array")``."""
    return SeparationEnv(**kwargs)
