"""What a test program hands back: values collected with `emit`, by section, printed as one ``RESULT`` JSON line.

No BlueSky here: programs that build their own simulation (a `SeparationEnv` must be its process's first) use
this alone; `harness` adds BlueSky started and the helpers around it.
"""

from __future__ import annotations

import json
import sys
import traceback
from collections.abc import Callable

ARGS: dict = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}

_RESULT: dict[str, dict] = {}
_SECTION = ["main"]


def emit(**values) -> None:
    """Collect values for the test (under the current section); printed as one JSON line at the end."""
    _RESULT.setdefault(_SECTION[0], {}).update(values)


def print_result() -> None:
    print("RESULT " + json.dumps(_RESULT, default=float))


def run_sections(sections: dict[str, Callable[[], None]]) -> None:
    """Run the sections ``ARGS["sections"]`` names (all of ``sections`` if none), in that order, each one's emits
    under its name; an exception is emitted as ``error`` instead of ending the program, so the others still run.
    Then print the result."""
    for name in ARGS.get("sections") or list(sections):
        _SECTION[0] = name
        try:
            sections[name]()
        except Exception:
            emit(error=traceback.format_exc())
    print_result()


def print_now(obj) -> None:
    """Print ``obj`` as the ``RESULT`` line now (flushed): for programs whose result is not by section, or that a
    test reads while they still run."""
    print("RESULT " + json.dumps(obj), flush=True)
