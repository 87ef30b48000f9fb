"""Environments over the core and the adapter: the PettingZoo env over one BlueSky (env.py), the vector env
of one process per environment (vector.py), the batched NumPy backend (fastsim.py), and what they share
(types.py); Ray actors for rollouts (ray.py)."""
