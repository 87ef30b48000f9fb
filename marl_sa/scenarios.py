"""Write sets of BlueSky scenario files for the training sector and evaluation cases a, b, c.

    python -m marl_sa.scenarios --case a --episodes 1000 --seed 0 --out scenarios/a

writes DIR/<case>_<seed>_<k>.scn for k = 0 .. N-1. Episode k depends only on (case, seed, k), so the same
command gives byte-identical files, and a smaller set is a prefix of a larger one with the same seed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from marl_sa.core.airspace import CASES, GENERATOR_VERSION, plan_episode, scn_filename, to_scn
from marl_sa.usage import EXIT_USAGE, OneLineParser, UsageError, fail

# The paper scores 1000 episodes per case; 100 times that is more than any run needs (its size on disk:
# docs/performance.md). A mistyped count beyond it would fill the disk, one file at a time, unannounced.
MAX_EPISODES = 100_000


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="python -m marl_sa.scenarios",
        description=__doc__.split("\n\n")[0],
        epilog=f"Generator version {GENERATOR_VERSION}. Files hold no simulator settings (DT, ASAS, ...).",
    )
    parser.add_argument("--case", required=True, choices=CASES, help="which sector structure")
    parser.add_argument("--episodes", required=True, type=int, metavar="N",
                        help=f"number of files, 1 <= N <= {MAX_EPISODES}")
    parser.add_argument("--seed", type=int, default=0, help="seed of the set, >= 0 (default 0)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="output folder, created if missing; files of the same names are replaced")
    return parser


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is not a directory: give a folder path")
    try:
        out.mkdir(parents=True, exist_ok=True)
        # os.access lies for root and on some mounts: try to write instead
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        raise UsageError(
            f"--out {out} cannot be created or written ({e.strerror}): choose a folder you can write to"
        ) from e


def write_set(case: str, episodes: int, seed: int, out: Path) -> list[Path]:
    """Write the set and return the paths written."""
    paths = []
    for k in range(episodes):
        path = out / scn_filename(case, seed, k)
        path.write_text(to_scn(plan_episode(case, seed, k)), encoding="ascii", newline="\n")
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.episodes < 1:
            raise UsageError(f"--episodes must be at least 1, got {args.episodes}")
        if args.episodes > MAX_EPISODES:
            raise UsageError(f"--episodes {args.episodes} is more than the {MAX_EPISODES} files one set may hold: "
                             f"give at most {MAX_EPISODES}, or write further sets with other --seed values")
        if args.seed < 0:
            raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
        _check_out_dir(args.out)
        paths = write_set(args.case, args.episodes, args.seed, args.out)
    except UsageError as e:
        return fail(e, EXIT_USAGE)
    except OSError as e:
        return fail(f"writing to --out {args.out} failed ({e.strerror}): check the folder", EXIT_USAGE)
    print(f"wrote {len(paths)} {args.case} scenarios (seed {args.seed}) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
