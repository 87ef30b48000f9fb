"""The numpy-only core: units, geometry, the observation spec, features, reward, metrics, the airspace
cases and the per-second episode logic (episode.py). Imports nothing above it: no torch, no bluesky."""
