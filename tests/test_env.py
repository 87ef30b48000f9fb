"""SeparationEnv on the real BlueSky: PettingZoo's own API test, seeding, terminations against truncations
on constructed cases, the zero-intruder case and spawn clearance.

BlueSky is a process-wide singleton, so every SeparationEnv lives in a subprocess. To pay BlueSky's start
(about 4 to 8 s) once, one subprocess (tests/bluesky_scripts/env_cases.py) runs every case in sequence, each a
fresh ``reset`` of the one simulation (which is itself a check that a reset leaves nothing behind), and prints one
JSON object with a section per case; each test below reads its section. A case that raised reports its
traceback in its section, so one broken case fails one test. The BlueSky workdir lives in tmp_path.

``start_script`` and ``collect`` are the helpers for these subprocesses; tests/test_vector.py uses them too.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from marl_sa.core import airspace
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

REPO = Path(__file__).resolve().parents[1]


def start_script(name: str, args: dict) -> subprocess.Popen:
    """Start the program ``tests.bluesky_scripts.<name>`` in a fresh interpreter at the repo root, ``args`` its
    ``ARGS``."""
    return subprocess.Popen([sys.executable, "-m", f"tests.bluesky_scripts.{name}", json.dumps(args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)


def collect(proc: subprocess.Popen, timeout_s: float = 300.0) -> dict:
    """Wait for a ``start_script`` process; return the object it emitted (its last RESULT line)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"timed out after {timeout_s} s\n{out[-2000:]}\n{err[-4000:]}") from None
    lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"exit {proc.returncode}\n{out[-2000:]}\n{err[-4000:]}"
    return json.loads(lines[-1][len("RESULT "):])


def run_script(name: str, args: dict, timeout_s: float = 300.0) -> dict:
    return collect(start_script(name, args), timeout_s)


CASES = ("nmac", "destination", "eta", "truncation", "spawn_clearance", "seeding", "bad_plan", "api", "render")


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("bluesky_env")
    return run_script("env_cases", dict(workdir=str(workdir), cases=list(CASES)), timeout_s=400)


def section(cases, name):
    out = cases[name]
    assert "error" not in out, out.get("error")
    return out


def check_invariants(out):
    assert out["problems"] == []
    assert out["after_end"] == "RuntimeError", "step() after the end must refuse"
    seen_done = set()
    for s in out["steps"]:
        assert not seen_done & set(s["agents"]), "no agent is revived"
        seen_done |= {a for a in s["acting"] if s["term"][a] or s["trunc"][a]}
        for a in s["acting"]:
            assert not (s["term"][a] and s["trunc"][a]), "terminated and truncated exclude each other"
            assert (a in s["agents"]) != (s["term"][a] or s["trunc"][a]), "an agent leaves iff it is done"


# --- PettingZoo's conformance test -------------------------------------------------------------------------


# possible_agents is fixed (PettingZoo: it does not change on reset) and lists every callsign the case can
# spawn, while an episode spawns N of them (or fewer before its time limit): this warning says exactly that,
# and is no defect. Every other warning (a live agent without an observation, a dead one given one, ...) is.
EXPECTED_WARNING = "No agents present but not all possible_agents are terminated or truncated"


@pytest.mark.bluesky
def test_parallel_api_test_passes(cases):
    runs = section(cases, "api")
    for name, run in runs.items():
        unexpected = [w for w in run["warnings"] if w != EXPECTED_WARNING]
        assert unexpected == [], (name, unexpected)
        assert run["possible"] == airspace.MAX_AIRCRAFT["training"]
    assert runs["small_plan"]["t"] > 250, "the small plan ran to its natural end, late spawn included"
    assert runs["training_truncated"]["t"] == pytest.approx(200.0), "the training sector ran to its limit"


# --- constructed cases ------------------------------------------------------------------------------------


def last_step(out):
    assert out["steps"], "the episode never stepped"
    return out["steps"][-1]


@pytest.mark.bluesky
def test_nmac_terminates_both_aircraft(cases):
    out = section(cases, "nmac")
    check_invariants(out)
    end = last_step(out)
    both = ["AC000", "AC001"]
    assert end["acting"] == both and end["agents"] == []
    assert all(end["term"][a] and not end["trunc"][a] for a in both)
    assert all(end["info"][a]["removed"] == "nmac" for a in both)
    assert all(end["rew"][a] == -100.0 for a in both)
    # 6 NM closing at about 2 x 52 m/s (TAS a little above CAS): contact after about 105 s.
    assert 95.0 < end["t"] < 112.0
    episode = end["info"]["AC000"]["episode"]
    assert episode["nmacs"] == 1 and episode["removed_nmac"] == 2
    # Before that, each saw the other as its one intruder; the zero observation marks the leaving step.
    before = out["steps"][-2]
    assert all(before["obs"][a]["n_mask"] == 1 for a in both)
    assert all(end["obs"][a]["ownship"] == [0.0, 0.0] and end["obs"][a]["n_mask"] == 0 for a in both)


@pytest.mark.bluesky
def test_arrival_terminates_and_lone_aircraft_sees_only_padding(cases):
    out = section(cases, "destination")
    check_invariants(out)
    end = last_step(out)
    assert end["term"] == {"AC000": True} and end["trunc"] == {"AC000": False}
    assert end["info"]["AC000"]["removed"] == "destination"
    assert 60.0 < end["t"] < 85.0, "2 NM at 100 kt: about 72 s"
    assert end["info"]["AC000"]["episode"]["removed_destination"] == 1
    # Zero intruders: every slot is padding, in every observation the aircraft got while flying.
    flying = [out["first"]["obs"]["AC000"]] + [s["obs"]["AC000"] for s in out["steps"][:-1]]
    assert len(flying) > 50
    for o in flying:
        assert o["n_mask"] == 0 and not o["intruders_nonzero"]
        assert o["ownship"][0] == pytest.approx(100 * KT_TO_MPS, abs=0.5)  # holds its desired CAS
        assert o["ownship"][1] < 0.5
    assert all(r > 0.99 for s in out["steps"][:-1] for r in s["rew"].values()), "alone at its desired speed"


@pytest.mark.bluesky
def test_eta_removal_terminates(cases):
    out = section(cases, "eta")
    check_invariants(out)
    end = last_step(out)
    assert end["term"] == {"AC000": True} and end["info"]["AC000"]["removed"] == "eta"
    due_s = 3 * NM_TO_M / (100 * KT_TO_MPS) + 30.0
    assert due_s - 10.0 < end["t"] < due_s + 5.0  # TAS slightly above CAS makes it due a little earlier
    assert out["steps"][-2]["obs"]["AC000"]["ownship"][0] < 1.0, "it hovered"


@pytest.mark.bluesky
def test_time_limit_truncates_not_terminates(cases):
    out = section(cases, "truncation")
    check_invariants(out)
    end = last_step(out)
    assert end["t"] == 40.0 and end["agents"] == []
    flying = ["AC000", "AC001"]
    assert sorted(end["acting"]) == flying
    # A flight that spawned in the last second never became an agent: no entry anywhere.
    assert sorted(end["obs"]) == flying and sorted(end["rew"]) == flying
    assert all(end["trunc"][a] and not end["term"][a] for a in flying)
    assert all("removed" not in end["info"][a] for a in flying)
    # The truncated agents get their real last observation, to bootstrap from.
    for a in flying:
        assert end["obs"][a]["ownship"][0] == pytest.approx(100 * KT_TO_MPS, abs=0.5)
        # the state at the limit: the other one, and the one that has just spawned 10 NM off AC000's route
        assert end["obs"][a]["n_mask"] == 2 and end["obs"][a]["padding_zero"]
    episode = end["info"]["AC000"]["episode"]
    # The metrics saw AC002 for its one second in the sky (as a BlueSky replay of the plan would).
    assert episode["aircraft"] == 3 and episode["sim_time_s"] == pytest.approx(40.0)


@pytest.mark.bluesky
def test_spawn_waits_for_a_clear_entry(cases):
    out = section(cases, "spawn_clearance")
    assert out["problems"] == []
    removed = [s for s in out["steps"] if s["term"].get("AC000")]
    assert len(removed) == 1 and removed[0]["info"]["AC000"]["removed"] == "eta"
    appear = next(s for s in out["steps"] if "AC001" in s["agents"])
    assert appear["t"] >= removed[0]["t"], "AC001 spawned while AC000 hovered at the entry"
    assert appear["t"] > 300.0
    assert not any(s["info"].get(a, {}).get("removed") == "nmac" for s in out["steps"] for a in s["info"])


# --- seeding ------------------------------------------------------------------------------------------


@pytest.mark.bluesky
def test_reset_with_a_seed_replays_the_episode(cases):
    out = section(cases, "seeding")
    a, again = out["a"], out["again"]
    assert a["hash"] == again["hash"] and a["spawns"] == again["spawns"] and a["t"] == again["t"]
    assert a["most_agents"] >= 2, "the replayed stretch had traffic to interact"
    assert a["t"] > 250.0
    assert out["other"]["spawns"] != a["spawns"], "another seed, another episode"
    assert out["a_short"]["hash"] != a["hash"]  # the hash covers the steps, not only the plan
    assert out["seq1"] == out["seq2"], "a new env with the same seed replays the same episodes"
    assert out["seq1"][0] != out["seq1"][1], "its episodes differ from one another"
    # A second live env in the process is refused, and says how to run several.
    assert out["second"] and "held by a SeparationEnv" in out["second"] and "VectorEnv" in out["second"]


@pytest.mark.bluesky
def test_a_plan_outside_possible_agents_is_refused(cases):
    errors = section(cases, "bad_plan")
    assert errors["unknown callsign"] and "XY123" in errors["unknown callsign"]
    assert errors["duplicate"]


# --- in the pytest process: no BlueSky needed --------------------------------------------------------------


def test_constructed_plans_use_possible_callsigns():
    # The subprocess cases rely on AC000.. being possible agents of the training case.
    assert airspace.possible_callsigns("training")[:4] == ("AC000", "AC001", "AC002", "AC003")


def test_config_is_checked_where_it_is_made():
    from marl_sa.envs.types import EnvConfig

    with pytest.raises(ValueError, match="unknown case"):
        EnvConfig(case="d")
    with pytest.raises(ValueError, match="max_episode_s"):
        EnvConfig(max_episode_s=0.0)
    stranger = airspace.Flight("XY123", 0.0, [[0.0, 0.0], [1e4, 0.0]], 50.0)
    plan = airspace.EpisodePlan("training", 0, 0, routes=(stranger.waypoints_m,), flights=(stranger,))
    with pytest.raises(ValueError, match="XY123"):
        EnvConfig(plan=plan)


@pytest.mark.bluesky
def test_render_draws_the_episode_so_far_as_an_rgb_array(cases):
    out = section(cases, "render")
    assert out["mode"] == "rgb_array" and out["modes"] == ["rgb_array"]
    h, w, c = out["shape"]
    assert c == 3 and h > 400 and w > 400 and out["dtype"] == "uint8" and out["distinct"] > 50
    assert out["none"] is None and any("render_mode" in m for m in out["warned"])
    assert out["bad"] and "one of None, rgb_array" in out["bad"]
