"""Every BlueSky scenario in ../shared/external-scenarios/bluesky runs with MARLSA advising for 600 s.

They were written by BlueSky's authors, not for us: fixed-wing and unknown aircraft types, flight levels,
CR line endings (super16, matrix6), CRLF (CIRCLE12), calls of missing files and commands for plugins that
are not loaded (``SYN``, the SYNTHETIC plugin's, is tried both ways). A random-weight transformer of the
paper's size advises every aircraft every second through ``NetworkAdvisor``, sampling its actions. Each
scenario must reach 600 s with no failed advisory cycle; what the plugin said is checked too.

The fast test runs them at DT 1 (the step the paper's agents act at); the slow ones at each file's own DT
(BlueSky's default 0.05 s: twenty steps a second), and ``0-demo-scenario.scn`` (875 airliners created over
its timeline, about 405 at once in its first seconds; it calls a sector file that is not there).
BlueSky's ``IC`` forces a ``.scn`` suffix, so ``CIRCLE12.SCN`` is copied as ``CIRCLE12.scn`` first. The BlueSky
side is tests/bluesky_scripts/external_scenarios.py.
"""

from __future__ import annotations

import shutil

import pytest

from .conftest import EXTERNAL_SCENARIOS

SIM_S = 600.0

def scenario_jobs(tmp_path, names):
    jobs = []
    for name in names:
        src = EXTERNAL_SCENARIOS / name
        dst = tmp_path / f"{src.stem}.scn"
        shutil.copy(src, dst)
        jobs.append(dict(name=name, path=str(dst), load=""))
    return jobs


def small_scenarios() -> list[str]:
    names = sorted(p.name for p in EXTERNAL_SCENARIOS.iterdir() if p.suffix.lower() == ".scn")
    return [n for n in names if not n.startswith("0-demo")]


def check(results, names, sim_s=SIM_S):
    for name in names:
        r = results[name]
        assert "Opened" in r["ic"], (name, r["ic"])
        assert sim_s <= r["simt"] <= sim_s + 1.0, name
        assert r["failed"] == [], (name, r["failed"])
        assert not any(w.startswith("tick:") for w in r["warnings"]), (name, r["warnings"])
        # One cycle per simulated second (a DT that does not divide 1 s makes it every 0.9 s or so).
        assert r["row"]["sim_time_s"] == pytest.approx(sim_s, abs=1.5), name
        assert r["ticks"] >= int(sim_s * 0.99), name
        print(f"{name}: {r['seen']} aircraft (most {r['most']} at once), DT {r['dt']:g}, "
              f"{r['wall_s']:.1f} s wall; {r['row']}; said: {r['warnings']}")


pytestmark = pytest.mark.skipif(not EXTERNAL_SCENARIOS.is_dir(), reason=f"no {EXTERNAL_SCENARIOS}")


def test_external_scenarios_run_600_s_with_advisories(run_bluesky, tmp_path):
    names = small_scenarios()
    assert len(names) >= 7
    jobs = scenario_jobs(tmp_path, names)
    # SYNTHETIC makes ASAS-SUPER8's traffic (SYN SUPER 8); loaded last, as ASAS-WALL's SYN WALL then
    # crashes stock BlueSky 1.1.1 itself (an IndexError in its OpenAP model, with or without MARLSA).
    jobs.append(dict(jobs[names.index("ASAS-SUPER8.scn")], name="ASAS-SUPER8.scn+SYNTHETIC", load="SYNTHETIC"))
    out = run_bluesky("external_scenarios", jobs=jobs, dt_s=1, sim_s=SIM_S, timeout_s=300)
    results = out["results"]
    check(results, [j["name"] for j in jobs])
    assert results["ASAS-SUPER8.scn+SYNTHETIC"]["seen"] == 8
    # Fixed-wing aircraft advised to slow down below their envelope are told so once per type, not per second.
    for name in ("funnel3.5.scn", "matrix6.scn", "super16.scn"):
        r = results[name]
        envelope = [m for m in r["marlsa"] if "cannot fly below" in m]
        assert r["seen"] >= 16 and envelope, name
        assert len(envelope) == len({m.split()[1] for m in envelope}), envelope
    # Scenarios that switch BlueSky's own MVP on get one word about it.
    assert "reso:MVP" in results["super16.scn"]["warnings"]


@pytest.mark.slow
def test_external_scenarios_at_their_own_dt(run_bluesky, tmp_path):
    names = small_scenarios()
    jobs = scenario_jobs(tmp_path, names)
    out = run_bluesky("external_scenarios", jobs=jobs, dt_s=0, sim_s=SIM_S, timeout_s=1800)
    check(out["results"], names)


@pytest.mark.slow
def test_demo_scenario_875_aircraft(run_bluesky, tmp_path):
    jobs = scenario_jobs(tmp_path, ["0-demo-scenario.scn"])
    out = run_bluesky("external_scenarios", jobs=jobs, dt_s=0, sim_s=SIM_S, timeout_s=1800)  # its own DT, 0.05 s
    check(out["results"], ["0-demo-scenario.scn"])
    r = out["results"]["0-demo-scenario.scn"]
    assert r["seen"] >= 500 and r["most"] >= 400  # its 875 CREs are spread over hours: 563 in 600 s
