"""Shared fixtures for tests that run the real BlueSky.

BlueSky is a process-wide singleton, so every such test runs a Python snippet in a fresh subprocess
(:func:`run_bluesky`) and reads back the JSON the snippet hands to ``emit``. All BlueSky folders live
under pytest's temporary directory: one workdir per session (its navdata cache is built once, which
saves about 2 s per process), and each test's files in its own ``tmp_path``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXTERNAL_SCENARIOS = Path(os.environ.get("MARL_SA_EXTERNAL_SCENARIOS", "/work/shared/external-scenarios/bluesky"))

# What every snippet starts with: BlueSky detached in the session's workdir with MARLSA loaded, and helpers.
PRELUDE = r'''
import json, sys, time
import numpy as np
ARGS = json.loads(sys.argv[1])
from marl_sa.adapter import sim
from marl_sa.deploy import advisor
from marl_sa.core.episode import DECREASE, HOLD, INCREASE, EpisodeRules
SIM = sim.Simulation(ARGS["workdir"], plugins=ARGS["plugins"])
BS = SIM.bs
HOST = advisor.current_host()
KT, FT, NM = 1852.0 / 3600.0, 0.3048, 1852.0
_RESULT = {}
SECTION = "main"


def emit(**values):
    """Collect values for the test (under the current SECTION); printed as one JSON line at the end."""
    _RESULT.setdefault(SECTION, {}).update(values)


def command(line):
    """Run one stack command now and return what BlueSky echoed for it."""
    sim.take_messages()
    sim.stack(line)
    BS.stack.process()
    return "\n".join(sim.take_messages())


def step(n=1):
    for _ in range(n):
        BS.sim.step()


def run_until(t_s):
    while BS.sim.simt < t_s - 1e-9:
        BS.sim.step()


def start(dt_s=1.0, seed=0):
    """A fresh episode: BlueSky reset, DT, the clock running (stack commands apply at the next step),
    and MARLSA as loaded: advisories off, policy none, default settings."""
    HOST.enabled, HOST.advisor, HOST.cfg = False, advisor.NoAdvisor(), EpisodeRules()
    SIM.reset(seed, sim.SimSettings(dt_s=dt_s))
    sim.take_messages()


class Fixed(advisor.Advisor):
    """A stub policy: the same action for every aircraft, every second."""

    needs_features = False

    def __init__(self, action):
        self.action = action
        self.name = f"fixed-{action}"

    def actions(self, tick):
        return np.full(len(tick.callsigns), self.action, dtype=np.int64)
'''

EPILOGUE = r'''
print("RESULT " + json.dumps(_RESULT, default=float))
'''


def run_python(code: str, *, cwd: Path, args: dict | None = None, timeout_s: float = 120.0) -> dict:
    """Run ``code`` in a fresh Python process (cwd ``cwd``); return the dict its ``RESULT`` line holds."""
    script = cwd / "snippet.py"
    script.write_text(code)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(script), json.dumps(args or {})], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout_s, env=env)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise AssertionError(f"snippet failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}\n{proc.stdout[-2000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def section(name: str, code: str) -> str:
    """``code`` as one section of a snippet: its emits go under ``name``, an exception is emitted as
    ``error`` instead of ending the snippet, so the other sections still run."""
    body = textwrap.indent(textwrap.dedent(code), "    ")
    return (f"SECTION = {name!r}\ntry:\n{body}\nexcept Exception:\n"
            "    import traceback\n    emit(error=traceback.format_exc())\n")


def run_sections(sections: dict[str, str], *, workdir: Path, out: Path, timeout_s: float = 120.0,
                 plugins=("MARLSA",), **args) -> dict[str, dict]:
    """Run each snippet of ``sections`` in turn in one fresh BlueSky process (one start-up for all);
    return what each emitted, by section name."""
    code = PRELUDE + "".join(section(name, body) for name, body in sections.items()) + EPILOGUE
    args = dict(args, workdir=str(workdir), out=str(out), plugins=list(plugins))
    return run_python(code, cwd=out, args=args, timeout_s=timeout_s)


@pytest.fixture(scope="session")
def bluesky_workdir(tmp_path_factory) -> Path:
    """One BlueSky workdir for the session (navdata cache, settings); plugins/ links to the repo's."""
    return tmp_path_factory.mktemp("bluesky")


@pytest.fixture
def run_bluesky(bluesky_workdir, tmp_path):
    """``run_bluesky(code, timeout_s=..., plugins=("MARLSA",), **args)``: run ``code`` after PRELUDE.

    The snippet sees ``ARGS`` (``args`` plus ``workdir`` and ``out``: this test's tmp_path), ``SIM``,
    ``BS``, ``HOST`` (the MARLSA plugin's host), ``command``, ``step``, ``run_until``, ``start``, ``Fixed``
    and ``emit``; what it emits comes back as a dict (an exception fails the test with its traceback).
    """

    def run(code: str, *, timeout_s: float = 120.0, plugins=("MARLSA",), **args) -> dict:
        out = run_sections({"main": code}, workdir=bluesky_workdir, out=tmp_path, timeout_s=timeout_s,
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
