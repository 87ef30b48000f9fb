# `make test-core` puts this folder first on PYTHONPATH, in its own process and every subprocess of its
# tests: a test marked nobluesky that reaches BlueSky after all fails here instead of running it.
raise RuntimeError("a test marked nobluesky started BlueSky: mark it bluesky (tests/conftest.py)")
