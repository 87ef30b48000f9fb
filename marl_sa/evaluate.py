"""``python -m marl_sa.evaluate``: the entry point of :mod:`marl_sa.evaluation.cli`."""

from marl_sa.evaluation.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
