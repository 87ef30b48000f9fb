"""Benchmarks: ``python -m marl_sa.bench env`` measures the environment against raw BlueSky.

In one run, on the same traffic (``--aircraft`` aircraft on parallel chords of the 30 NM sector, 8 NM
apart, alternately east- and westbound at 100 kt, all present from the first second: no conflicts, no
removals, so every second simulates the same aircraft), with the environment's simulator settings:

- raw BlueSky: ``bs.sim.step()`` alone, in one process, and in two processes side by side;
- the single environment: ``SeparationEnv.step`` (PettingZoo dicts) and ``step_arrays`` (the vector
  workers' core), every agent holding its speed; ``step_arrays`` also in two processes side by side, with
  nothing exchanged: the ceiling of any two-worker vector env, which runs that step in each worker;
- ``step_arrays`` with the episode tracker's per-second work free (``EpisodeTracker.update`` returns the tick of
  the first second again, in no time), alone and two side by side: the bound that no faster metrics,
  reward and features (a compiled kernel included) can pass, since what is left is reading BlueSky's state,
  writing the advisories and the env's own bookkeeping;
- ``VectorEnv`` with 1, 2 and 4 workers, and with 2 environments of which one runs in this process
  (``in_process=True``): steps/s per environment and in total.

Every process is started first; then the measurements take turns in rounds of ``--steps`` steps each
(every one starting from a reset to the same traffic), so that other load on a shared machine falls on
neighbours alike. A rate is the median over the rounds; a ratio is the median of the rounds' own ratios,
and is compared with the targets of issue 4. Wall-clock rates are what a run gets; on a machine that others
load they are noisy, so the CPU time that our processes spent (parent and workers) is reported beside them:
its ratios measure the environment's overhead whatever the load (but not the time a lockstep step waits;
and a vector worker's CPU time includes its polling between steps, see ``vector.SPIN_S``).
``--profile`` adds where the single environment's time per step goes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from marl_sa.core import airspace
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

TARGET_SINGLE = 0.85  # single env steps/s against raw BlueSky in one process
TARGET_TWO_WORKERS = 0.9  # per-env steps/s of 2 workers against 2 raw BlueSky processes side by side
CHORD_SPACING_NM = 8.0  # more than the 5 NM protection zone: the aircraft never conflict
CAS_KT = 100.0
MAX_BENCH_AIRCRAFT = 6  # parallel chords that fit the sector and stay longer than a run in it


def bench_plan(n_aircraft: int) -> airspace.EpisodePlan:
    """``n_aircraft`` aircraft on parallel east-west chords, alternating direction, spawned at 0 s."""
    if not 1 <= n_aircraft <= MAX_BENCH_AIRCRAFT:
        raise ValueError(f"--aircraft must be in 1..{MAX_BENCH_AIRCRAFT}")
    r_m = airspace.SECTOR_RADIUS_M
    flights = []
    for k in range(n_aircraft):
        y_m = (k - (n_aircraft - 1) / 2.0) * CHORD_SPACING_NM * NM_TO_M
        x_m = float(np.sqrt(r_m**2 - y_m**2))
        ends = np.array([[-x_m, y_m], [x_m, y_m]])
        flights.append(airspace.Flight(airspace.callsign(k), 0.0, ends if k % 2 == 0 else ends[::-1],
                                       CAS_KT * KT_TO_MPS))
    return airspace.EpisodePlan("training", 0, 0, routes=tuple(f.waypoints_m for f in flights),
                                flights=tuple(flights))


def max_steps(n_aircraft: int) -> int:
    """Steps before the first aircraft of the bench plan reaches the end of its chord (with 5 % margin)."""
    shortest_m = min(f.route_length_m for f in bench_plan(n_aircraft).flights)
    return int(0.95 * shortest_m / (CAS_KT * KT_TO_MPS * 1.03))  # TAS is about 2 % above CAS at 1500 ft


# --- the measuring processes (one BlueSky each) ----------------------------------------------------------


def _child(args) -> None:
    """A subprocess with one BlueSky: answers ``KIND STEPS`` lines on stdin with one JSON line each."""
    from marl_sa.adapter.sim import SimSettings
    from marl_sa.envs.env import SeparationEnv
    from marl_sa.envs.types import EnvConfig

    plan = bench_plan(args.aircraft)
    plain = EnvConfig(plan=plan)
    # The same BlueSky with its own conflict detection on (ASAS ON, 5 NM, 120 s), for reference: the raw rate the
    # environment's settings (ASAS off, sim.SimSettings) start from. One env (a process has one), its settings
    # swapped before the reset that applies them.
    with_asas = EnvConfig(plan=plan, settings=SimSettings(asas=True))
    env = SeparationEnv(plain, seed=0, workdir=args.workdir)
    bs = env._sim.bs

    def raw(steps):
        for _ in range(steps):
            bs.sim.step()

    def arrays(steps):
        hold = np.ones(args.aircraft, dtype=np.int64)
        for _ in range(steps):
            env.step_arrays(hold)

    def dicts(steps):
        for _ in range(steps):
            env.step({a: 1 for a in env.agents})

    def free_controller(steps):
        # The traffic never changes (no conflicts, no removals, no spawns after 0 s), so the first tick is
        # what every later second would have produced, less its clock: the env runs its step around it.
        tracker = env.tracker
        first = tracker.update(env._sim.snapshot(), with_reward=True)
        tracker.update = lambda *_, **__: first
        try:
            arrays(steps)
        finally:
            del tracker.update

    runs = {"raw": raw, "raw_asas": raw, "step_arrays": arrays, "step": dicts, "free_controller": free_controller}
    print("READY", flush=True)
    for line in sys.stdin:
        kind, steps = line.split()
        # The aircraft, created by the env's own commands: the same traffic every time.
        env.config = with_asas if kind == "raw_asas" else plain
        env.reset(seed=0)
        assert bs.traf.ntraf == args.aircraft
        if kind == "profile":
            out = _profile(env, int(steps))
        else:
            t0, c0 = time.perf_counter(), time.process_time()
            runs[kind](int(steps))
            out = [time.perf_counter() - t0, time.process_time() - c0]
        print("RESULT " + json.dumps(out), flush=True)


def _profile(env, steps: int) -> dict[str, float]:
    """Mean wall time per step (us) of each part of ``step_arrays``, by wrapping the parts in timers."""
    from marl_sa.adapter import sim
    from marl_sa.core import engine, episode, features, metrics
    from marl_sa.envs import env as env_module

    totals: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                totals[name] = totals.get(name, 0.0) + time.perf_counter() - t0
        return wrapper

    patches = [
        (sim.Simulation, "step", "BlueSky step"),
        (sim.Simulation, "snapshot", "snapshot"),
        (episode.EpisodeTracker, "update", "controller.update (all)"),
        (metrics, "pairwise", "  pairwise geometry"),
        (engine, "reward_of", "  reward"),
        (metrics.EpisodeSums, "add_second", "  metrics"),
        (features, "observe_pairs", "  features"),
        (episode.EpisodeTracker, "cas_targets", "cas_targets"),
        (env_module.sim, "set_cas_targets", "set_cas_targets"),
        (env_module.SeparationEnv, "step_arrays", "step_arrays (all)"),
    ]
    saved = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in patches]
    for owner, attr, name in patches:
        setattr(owner, attr, timed(name, getattr(owner, attr)))
    try:
        hold = np.ones(len(env.agents), dtype=np.int64)
        for _ in range(steps):
            env.step_arrays(hold)
    finally:
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)
    per_step = {name: 1e6 * t / steps for name, t in totals.items()}
    inner = sum(v for k, v in per_step.items() if k.startswith("  "))
    per_step["  controller's own"] = per_step["controller.update (all)"] - inner
    outer = ("BlueSky step", "snapshot", "controller.update (all)", "cas_targets", "set_cas_targets")
    per_step["env's own (rest)"] = per_step["step_arrays (all)"] - sum(per_step[k] for k in outer)
    return per_step


class _Child:
    """A measuring subprocess; ``send`` starts a run, ``take`` waits for its answer."""

    def __init__(self, args, workdir: Path):
        cmd = [sys.executable, "-m", "marl_sa.bench", "_child", "--aircraft", str(args.aircraft),
               "--workdir", str(workdir)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ready(self) -> None:
        line = self.proc.stdout.readline()
        if not line.startswith("READY"):
            raise RuntimeError(f"benchmark process did not start (exit {self.proc.poll()}): {line!r}")

    def send(self, kind: str, steps: int) -> None:
        self.proc.stdin.write(f"{kind} {steps}\n")
        self.proc.stdin.flush()

    def take(self):
        line = self.proc.stdout.readline()
        if not line.startswith("RESULT "):
            raise RuntimeError(f"benchmark process failed (exit {self.proc.poll()}): {line!r}")
        return json.loads(line[len("RESULT "):])

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(30)


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc; 10 ms resolution)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS


_CLOCK_TICKS = float(os.sysconf("SC_CLK_TCK"))  # the unit of /proc/<pid>/stat's CPU times


def _vector_run(vec, steps: int) -> list[float]:
    """[wall s, CPU s per environment (workers and parent)] of ``steps`` lockstep steps."""
    batch = vec.reset()
    hold = np.ones(len(batch.callsigns), dtype=np.int64)
    t0, c0, w0 = time.perf_counter(), time.process_time(), sum(_cpu_s(p) for p in vec.pids)
    for _ in range(steps):
        vec.step(hold)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0 + sum(_cpu_s(p) for p in vec.pids) - w0
    return [wall, cpu / vec.n_envs]


def run_env_bench(args) -> dict:
    from marl_sa.envs.types import EnvConfig
    from marl_sa.envs.vector import VectorEnv

    workdir = Path(args.workdir).resolve()
    t_start = time.perf_counter()
    single, pair = _Child(args, workdir), [_Child(args, workdir), _Child(args, workdir)]
    config = EnvConfig(plan=bench_plan(args.aircraft))
    vecs = {str(n): VectorEnv(n, seed=0, config=config, workdir=workdir) for n in (1, 2, 4)}
    # Environment 0 in this process: the bench's own BlueSky, which nothing else here uses.
    vecs["2_in_process"] = VectorEnv(2, seed=0, config=config, workdir=workdir, in_process=True)
    kinds = ("raw", "raw_asas", "step_arrays", "step", "free_controller", "side_by_side", "env_side_by_side",
             "free_side_by_side", *vecs)
    times: dict[str, list[list[float]]] = {k: [] for k in kinds}  # per round: [wall s, CPU s per env]
    try:
        for child in (single, *pair):
            child.ready()
        for vec in vecs.values():
            vec.reset()  # waits for the workers' BlueSky start
        for _ in range(args.repeats):
            for kind in ("raw", "raw_asas", "step_arrays", "step", "free_controller"):
                single.send(kind, args.steps)
                times[kind].append(single.take())
            for kind, child_kind in (("side_by_side", "raw"), ("env_side_by_side", "step_arrays"),
                                     ("free_side_by_side", "free_controller")):
                for child in pair:
                    child.send(child_kind, args.steps)
                both = [child.take() for child in pair]
                # The pair's wall time is its slower one's; its CPU time per process the mean.
                times[kind].append([max(w for w, _ in both), float(np.mean([c for _, c in both]))])
            for kind, vec in vecs.items():
                times[kind].append(_vector_run(vec, args.steps))
        profile = None
        if args.profile:
            single.send("profile", args.steps)
            profile = single.take()
    finally:
        for vec in vecs.values():
            vec.close()
        for child in (single, *pair):
            child.close()
    rates = {k: float(np.median(args.steps / np.array(v)[:, 0])) for k, v in times.items()}
    cpu_rates = {k: float(np.median(args.steps / np.array(v)[:, 1])) for k, v in times.items()}
    return dict(aircraft=args.aircraft, steps=args.steps, repeats=args.repeats, rates=rates, cpu_rates=cpu_rates,
                times=times, profile_us=profile, wall_s=time.perf_counter() - t_start)


def round_ratio(res: dict, kind: str, base: str, column: int = 0) -> float:
    """Median over the rounds of the rate of ``kind`` over that of ``base`` in the same round
    (column 0: wall-clock, 1: CPU time)."""
    times = res["times"]
    return float(np.median(np.array(times[base])[:, column] / np.array(times[kind])[:, column]))


def report(res: dict) -> str:
    r = res["rates"]
    one, pair = "raw, 1 process", "raw, 2 side by side"
    rows = [
        ("raw BlueSky, 1 process", "raw", 1, None, ""),
        ("raw BlueSky, 2 processes side by side", "side_by_side", 2, "raw", one),
        ("raw BlueSky with ASAS ON (for reference)", "raw_asas", 1, "raw", one),
        ("SeparationEnv.step_arrays", "step_arrays", 1, "raw", f"{one} (target >= {TARGET_SINGLE})"),
        ("SeparationEnv.step (PettingZoo dicts)", "step", 1, "raw", f"{one} (target >= {TARGET_SINGLE})"),
        # Two single envs with no exchange between them: what any 2-worker layout could reach at best.
        ("SeparationEnv.step_arrays, 2 processes side by side", "env_side_by_side", 2, "side_by_side", pair),
        # What is left with metrics, reward and features at zero cost: no faster episode tracker gets past it.
        ("step_arrays with the episode tracker's work free (bound of any faster controller)", "free_controller", 1,
         "raw", one),
        ("the same, 2 processes side by side", "free_side_by_side", 2, "side_by_side", pair),
        ("VectorEnv, 1 worker", "1", 1, "raw", one),
        ("VectorEnv, 2 workers", "2", 2, "side_by_side", f"{pair} (target >= {TARGET_TWO_WORKERS})"),
        ("VectorEnv, 2 envs, env 0 in this process (in_process=True)", "2_in_process", 2, "side_by_side",
         f"{pair} (target >= {TARGET_TWO_WORKERS})"),
        ("VectorEnv, 4 workers", "4", 4, "side_by_side", pair),
    ]
    c = res["cpu_rates"]

    def fmt(ratio):
        return "" if ratio is None else f"{ratio:.2f}"

    lines = [f"Traffic: {res['aircraft']} aircraft (parallel chords, {CAS_KT:g} kt, no conflicts); env settings "
             f"(DT 1, ASAS OFF); every agent holds its speed. {res['repeats']} interleaved rounds of "
             f"{res['steps']} steps per measurement; medians over the rounds.", "",
             "| what | steps/s per env | steps/s total | ratio | per CPU-s per env | CPU ratio | ratio against |",
             "| --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for name, kind, n, base, against in rows:
        wall_ratio = None if base is None else round_ratio(res, kind, base, 0)
        cpu_ratio = None if base is None else round_ratio(res, kind, base, 1)
        lines.append(f"| {name} | {r[kind]:,.0f} | {n * r[kind]:,.0f} | {fmt(wall_ratio)} | {c[kind]:,.0f} "
                     f"| {fmt(cpu_ratio)} | {against} |")
    if res.get("profile_us"):
        lines += ["", "Single env, time per step by part (us; the timers add about 1 us per part):", ""]
        lines += [f"    {name:<28} {us:8.1f}" for name, us in res["profile_us"].items()]
    lines += ["", f"(the whole benchmark: {res['wall_s']:.0f} s)"]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m marl_sa.bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=["env", "_child"], help="env: the environment benchmark")
    parser.add_argument("--aircraft", type=int, default=4, help=f"aircraft in the sky (1..{MAX_BENCH_AIRCRAFT})")
    parser.add_argument("--steps", type=int, default=300, help="steps per run (default 300)")
    parser.add_argument("--repeats", type=int, default=15, help="interleaved rounds (default 15)")
    parser.add_argument("--workdir", default=".bluesky", help="BlueSky workdir (default .bluesky)")
    parser.add_argument("--profile", action="store_true", help="also time the parts of the single env's step")
    parser.add_argument("--json", type=Path, default=None, help="also write the measurements here")
    args = parser.parse_args(argv)
    bench_plan(args.aircraft)  # checks the count
    if args.what == "_child":
        _child(args)
        return 0
    limit = max_steps(args.aircraft)
    if args.steps > limit:
        parser.error(f"--steps: at most {limit} with {args.aircraft} aircraft (then the first one arrives)")
    res = run_env_bench(args)
    print(report(res))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
