"""The BlueSky adapter (sim.py): the only module of marl_sa that imports ``bluesky``."""
