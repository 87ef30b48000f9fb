"""``marl-sa``: one command for the package's tools, each the same as its ``python -m marl_sa.<tool>``.

    marl-sa train --backend fast --updates 200          # python -m marl_sa.train
    marl-sa evaluate --policy none mvp --cases a        # python -m marl_sa.evaluate
    marl-sa scenarios --case a --episodes 50 --out DIR  # python -m marl_sa.scenarios
    marl-sa plots curves RUN... --out curves.png        # python -m marl_sa.plots
    marl-sa verify experiments/results/recipe           # python -m marl_sa.verify
    marl-sa bluesky-workdir DIR                         # python -m marl_sa.adapter.sim --prepare-workdir DIR
    marl-sa demo                                        # python -m marl_sa.demo
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

TOOLS = {"train": "marl_sa.rl.train", "evaluate": "marl_sa.evaluation.cli", "scenarios": "marl_sa.scenarios",
         "plots": "marl_sa.plots", "bluesky-workdir": "marl_sa.adapter.sim", "demo": "marl_sa.demo",
         "checkpoint": "marl_sa.rl.checkpoint", "verify": "marl_sa.evaluation.verify"}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    tool, rest = argv[0], argv[1:]
    if tool not in TOOLS:
        print(f"error: unknown tool {tool!r}; one of {', '.join(TOOLS)} (marl-sa --help)", file=sys.stderr)
        return 2
    if tool == "bluesky-workdir" and rest and not rest[0].startswith("-"):
        rest = ["--prepare-workdir", *rest]
    sys.argv = [f"marl-sa {tool}", *rest]
    return int(importlib.import_module(TOOLS[tool]).main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
