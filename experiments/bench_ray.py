"""Ray against the subprocess paths on one machine, in one run (marl_sa.evaluation.ray):

* evaluation, episodes per second: ``python -m marl_sa.evaluate`` on the same files with the subprocess pool
  and with Ray's episode actors, the same number of workers;
* rollouts, env-seconds per second: the subprocess VectorEnv and RayVectorEnv (BlueSky, one env per process),
  and FastVectorEnv against RayVectorEnv's fast-backend shards, stepped with fixed actions (no policy).

    python experiments/bench_ray.py
    python experiments/bench_ray.py --case b --episodes 8 --workers 2 --steps 2000 --fast-envs 32

Ray's own start (``ray.init``) is timed apart and left out of the rates; an evaluation's rate includes the
BlueSky starts of its workers, the same number on both sides. Each side runs ``--repeats`` times, alternating
which goes first; the table has their means (stderr each run's), the last column Ray's over the other's.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from marl_sa.envs.fastsim import FastVectorEnv
from marl_sa.envs.types import EnvConfig
from marl_sa.envs.vector import VectorEnv
from marl_sa.evaluation import cli as E
from marl_sa.evaluation import results as RESULTS
from marl_sa.scenarios import write_set


def evaluate_rate(files: list[str], out: Path, workers: int, time_limit_s: float, workdir: Path,
                  on_ray: bool) -> float:
    """Episodes per second of one evaluation of ``files`` (policy none) with the pool or with Ray."""
    from marl_sa.evaluation import ray as ray_backend

    argv = ["--policy", "none", "--scenarios", *files, "--out", str(out), "--workers", str(workers),
            "--time-limit", str(time_limit_s), "--no-tracks", "--bluesky-dir", str(workdir)]
    pool = E.run_batch
    # What --ray will select in evaluate(): until that flag is there, the same function swapped in.
    E.run_batch = ray_backend.run_batch if on_ray else pool
    try:
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            code = E.main(argv)
        wall_s = time.perf_counter() - t0
    finally:
        E.run_batch = pool
    rows = RESULTS.read_rows(out / "episodes.csv")
    if code != E.EXIT_OK or len(rows) != len(files):
        raise SystemExit(f"evaluation into {out} ended with code {code} and {len(rows)} rows of {len(files)}")
    return len(files) / wall_s


def rollout_rate(vec, steps: int) -> float:
    """Env-seconds per second of ``steps`` lockstep steps of ``vec`` (its start and first reset left out); closes
    it."""
    with vec:
        batch = vec.reset()
        t0 = time.perf_counter()
        for t in range(steps):
            actions = np.array([(int(cs[2:]) + t) % 3 for cs in batch.callsigns], dtype=np.int64)
            batch = vec.step(actions).batch
        return vec.n_envs * steps / (time.perf_counter() - t0)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python experiments/bench_ray.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", default="b", help="airspace case of the evaluation files and the rollouts")
    p.add_argument("--episodes", type=int, default=6, help="evaluation files (episodes per backend)")
    p.add_argument("--time-limit", type=float, default=2000.0, metavar="S", help="simulated seconds per episode")
    p.add_argument("--workers", type=int, default=2, help="evaluation workers and BlueSky rollout envs")
    p.add_argument("--steps", type=int, default=1500, help="rollout steps (simulated seconds) per env")
    p.add_argument("--fast-envs", type=int, default=16, help="fast-backend envs, in one actor per worker on Ray")
    p.add_argument("--repeats", type=int, default=2, help="runs of each side, alternating which goes first")
    p.add_argument("--bluesky-dir", default=None, metavar="DIR", help="BlueSky workdir (default: a temporary one)")
    args = p.parse_args(argv)
    if min(args.episodes, args.workers, args.steps, args.fast_envs, args.repeats) < 1 or not args.time_limit > 0:
        p.error("--episodes, --workers, --steps, --fast-envs and --repeats must be at least 1, --time-limit positive")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import ray

    from marl_sa.envs import ray as ray_backend

    tmp = Path(tempfile.mkdtemp(prefix="marl-sa-bench-ray-"))
    workdir = Path(args.bluesky_dir) if args.bluesky_dir else tmp / "bluesky"
    rows = []
    try:
        (tmp / "scenarios").mkdir()
        files = [str(p) for p in write_set(args.case, args.episodes, 0, tmp / "scenarios")]
        # The workdir's first BlueSky builds its navdata cache, and the others wait for it: not in any rate.
        evaluate_rate(files[:1], tmp / "warm-up", 1, args.time_limit, workdir, on_ray=False)
        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False,
                 log_to_driver=False)
        ray_start_s = time.perf_counter() - t0
        config = EnvConfig(case=args.case)
        per_actor = -(-args.fast_envs // args.workers)
        sides = {
            f"evaluation, {args.episodes} episodes of case {args.case}, {args.workers} workers: the pool vs Ray's "
            "episode actors": ("episodes/s", lambda on_ray, rep: evaluate_rate(
                files, tmp / f"eval-{rep}-{on_ray}", args.workers, args.time_limit, workdir, on_ray)),
            f"rollout, BlueSky, {args.workers} envs x {args.steps} s: VectorEnv's workers vs Ray actors": (
                "env-s/s", lambda on_ray, rep: rollout_rate(
                    ray_backend.RayVectorEnv(args.workers, rep, config, workdir=workdir) if on_ray
                    else VectorEnv(args.workers, rep, config, workdir=workdir), args.steps)),
            f"rollout, fast, {args.fast_envs} envs x {args.steps} s: FastVectorEnv in this process vs Ray shards of "
            f"{per_actor}": ("env-s/s", lambda on_ray, rep: rollout_rate(
                ray_backend.RayVectorEnv(args.fast_envs, rep, config, backend="fast", envs_per_actor=per_actor)
                if on_ray else FastVectorEnv(args.fast_envs, rep, config), args.steps)),
        }
        for what, (unit, rate) in sides.items():
            rates = {False: [], True: []}
            for rep in range(args.repeats):
                # Alternate which side goes first: a machine whose load drifts favours neither.
                for on_ray in (False, True) if rep % 2 == 0 else (True, False):
                    rates[on_ray].append(rate(on_ray, rep))
            rows.append((what, unit, float(np.mean(rates[False])), float(np.mean(rates[True]))))
            print(f"{what}: without Ray {rates[False]}, Ray {rates[True]} {unit}", file=sys.stderr, flush=True)
    finally:
        ray.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"ray.init: {ray_start_s:.1f} s (not in the rates); {os.cpu_count()} cores\n")
    print("| what | unit | without Ray | Ray | Ray / without |")
    print("| --- | --- | ---: | ---: | ---: |")
    for what, unit, here, there in rows:
        print(f"| {what} | {unit} | {here:.3g} | {there:.3g} | {there / here:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
