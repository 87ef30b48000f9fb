"""``python -m marl_sa.verify``: the entry point of :mod:`marl_sa.evaluation.verify`."""

from marl_sa.evaluation.verify import main

if __name__ == "__main__":
    raise SystemExit(main())
