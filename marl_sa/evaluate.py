"""``python -m marl_sa.evaluate``: the entry point of :mod:`marl_sa.evaluation.evaluate`."""

from marl_sa.evaluation.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
