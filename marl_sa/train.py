"""``python -m marl_sa.train``: the entry point of :mod:`marl_sa.rl.train`."""

from marl_sa.rl.train import main

if __name__ == "__main__":
    raise SystemExit(main())
