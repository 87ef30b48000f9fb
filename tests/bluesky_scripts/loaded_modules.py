"""Import the modules ``ARGS["modules"]`` names in a fresh interpreter and emit which modules of the top-level
packages ``ARGS["watch"]`` that loaded: the tests that a module needs no optional dependency. No BlueSky."""

from __future__ import annotations

import importlib
import sys

from tests.bluesky_scripts.results import ARGS, emit, print_result

if __name__ == "__main__":
    for name in ARGS["modules"]:
        importlib.import_module(name)
    watch = set(ARGS["watch"])
    emit(loaded=sorted(m for m in sys.modules if m.partition(".")[0] in watch))
    print_result()
