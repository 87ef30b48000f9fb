"""Shared fixtures for tests that run the real BlueSky.

BlueSky is a process-wide singleton, so every such test runs a program of tests/bluesky_scripts in a fresh
subprocess (:func:`run_bluesky`, :func:`run_sections`, :func:`run_script`) and reads back the JSON the program
hands to ``emit``. All BlueSky folders live under pytest's temporary directory: one workdir per session (its
navdata cache is built once, which saves about 2 s per process), and each test's files in its own ``tmp_path``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXTERNAL_SCENARIOS = Path(os.environ.get("MARL_SA_EXTERNAL_SCENARIOS", "/work/shared/external-scenarios/bluesky"))

SCRIPTS = "tests.bluesky_scripts"


def run_script(name: str, *, cwd: Path, args: dict | None = None, timeout_s: float = 120.0) -> dict[str, dict]:
    """Run the program ``tests.bluesky_scripts.<name>`` in a fresh Python process (cwd ``cwd``, ``args`` as its
    JSON argument); return the dict its ``RESULT`` line holds: what each of its sections emitted, by name."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-m", f"{SCRIPTS}.{name}", json.dumps(args or {})], capture_output=True,
                          text=True, cwd=cwd, timeout=timeout_s, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise AssertionError(f"{name} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}\n{proc.stdout[-2000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def run_sections(name: str, sections: list[str] | None = None, *, workdir: Path, out: Path, timeout_s: float = 120.0,
                 plugins=("MARLSA",), **args) -> dict[str, dict]:
    """Run the BlueSky program ``tests.bluesky_scripts.<name>`` (which imports `tests.bluesky_scripts.harness`):
    each of its ``sections`` (all of them if None) in turn in one fresh BlueSky process (one start-up for all);
    return what each emitted, by section name (an exception as ``error``)."""
    args = dict(args, workdir=str(workdir), out=str(out), plugins=list(plugins), sections=sections)
    return run_script(name, cwd=out, args=args, timeout_s=timeout_s)


@pytest.fixture(scope="session")
def bluesky_workdir(tmp_path_factory) -> Path:
    """One BlueSky workdir for the session (navdata cache, settings); plugins/ links to the repo's."""
    return tmp_path_factory.mktemp("bluesky")


@pytest.fixture
def run_bluesky(bluesky_workdir, tmp_path):
    """``run_bluesky(name, timeout_s=..., plugins=("MARLSA",), **args)``: run the BlueSky program
    ``tests.bluesky_scripts.<name>``, whose one section is ``main``.

    The program sees ``ARGS`` (``args`` plus ``workdir`` and ``out``: this test's tmp_path) and the helpers of
    `tests.bluesky_scripts.harness`; what it emits comes back as a dict (an exception fails the test with its
    traceback).
    """

    def run(name: str, *, timeout_s: float = 120.0, plugins=("MARLSA",), **args) -> dict:
        out = run_sections(name, ["main"], workdir=bluesky_workdir, out=tmp_path, timeout_s=timeout_s,
                           plugins=plugins, **args)["main"]
        assert "error" not in out, out["error"]
        return out

    return run


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tests run small models: one thread is as fast, and immune to a busy machine's descheduled second."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# Tests that reach BlueSky: those that take its fixtures (directly or through another fixture), and those
# marked ``bluesky``, which start it some other way (a SeparationEnv, a BlueSky evaluation in a subprocess).
# Every other test is marked ``nobluesky``: `make test-core` runs them with BlueSky made unimportable.
BLUESKY_FIXTURES = frozenset({"bluesky_workdir", "run_bluesky"})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if not (BLUESKY_FIXTURES & set(getattr(item, "fixturenames", ())) or item.get_closest_marker("bluesky")):
            item.add_marker(pytest.mark.nobluesky)
