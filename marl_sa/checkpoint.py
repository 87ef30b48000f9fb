"""``python -m marl_sa.checkpoint``: the entry point of :mod:`marl_sa.rl.checkpoint`."""

from marl_sa.rl.checkpoint import main

if __name__ == "__main__":
    raise SystemExit(main())
