"""tests/test_evaluate.py's parent-side policy check: ``evaluate.main`` on each bad policy of ``ARGS["bad"]``
(pairs of name and ``--policy`` value) beside none, after checking that ``ARGS["good"]`` passes; prints, as its
``RESULT`` line, what each said (exit code, stderr, wall seconds) and whether torch was imported. No BlueSky."""

from __future__ import annotations

import contextlib
import io
import sys
import time

from marl_sa.evaluation import cli as E
from tests.bluesky_scripts.results import ARGS, print_now

if __name__ == "__main__":
    E.check_policy_files(E.resolve_policies(["none", ARGS["good"]]))
    said = {}
    for name, path in ARGS["bad"]:
        err = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stderr(err):
            code = E.main(["--policy", "none", path, "--cases", "a", "--episodes", "1", "--out", ARGS["out"]])
        said[name] = (code, err.getvalue(), time.perf_counter() - t0)
    print_now({"said": said, "torch": "torch" in sys.modules})
