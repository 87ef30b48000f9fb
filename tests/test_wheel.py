"""The wheel as a user installs it: built from this checkout, installed on its own, run from a clean folder.

It must carry the BlueSky plugin and the shipped policy and find them without the checkout: a SeparationEnv
episode in a fresh folder, and an evaluation of the shipped policy through the plugin, with the wheel's
``marl-sa`` command. The wheel goes into its own target folder (no dependencies: the venv's serve), and the
checkout is kept off the path so that nothing can come from it.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import REPO

pytestmark = pytest.mark.slow

@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    root = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(REPO),
                    "-w", str(root / "dist")], check=True, capture_output=True, timeout=300)
    wheel = next((root / "dist").glob("marl_sa-*.whl"))
    target = root / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    clean = root / "clean"
    clean.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MARL_SA_BLUESKY_DIR")}
    env["PYTHONPATH"] = str(target)
    return dict(target=target, clean=clean, env=env)


def test_an_episode_runs_in_a_clean_folder_from_the_wheel(installed):
    target = str(installed["target"])
    script = REPO / "tests" / "bluesky_scripts" / "wheel_episode.py"
    res = subprocess.run([sys.executable, "-P", str(script), target], cwd=installed["clean"], env=installed["env"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"plugins {target}/marl_sa/bluesky_plugins" in res.stdout
    assert (installed["clean"] / ".bluesky" / "plugins").resolve() == Path(target, "marl_sa", "bluesky_plugins")


def test_the_wheels_command_evaluates_its_shipped_policy(installed):
    policy = installed["target"] / "marl_sa" / "default_policy" / "policy.safetensors"
    command = installed["target"] / "bin" / "marl-sa"
    res = subprocess.run([sys.executable, str(command), "evaluate", "--policy", f"shipped={policy}", "--cases", "a",
                          "--episodes", "1", "--workers", "1", "--out", "eval"], cwd=installed["clean"],
                         env=installed["env"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    with open(installed["clean"] / "eval" / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["policy"], r["status"]) for r in rows] == [("shipped", "ok")]
