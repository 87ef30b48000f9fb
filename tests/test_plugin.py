"""The MARLSA plugin in a real BlueSky: loading, timing, advisories, removals, metrics, log, bad input, headless.

The BlueSky side is tests/bluesky_scripts/plugin.py, a section per test, all run in one fresh subprocess
(conftest.run_sections); the checks happen here, on what each section emitted. Geometry is set up at the equator,
where 1 NM is 1/60 degree of latitude to within 0.1 %.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from marl_sa.adapter import sim
from marl_sa.core.snapshot import Snapshot
from marl_sa.core.units import KT_TO_MPS, NM_TO_M, R_PZ_M
from marl_sa.deploy import advisor

from .conftest import REPO, run_sections

SUBCOMMANDS = ("POLICY", "ON", "OFF", "DESIRED", "METRICS", "LOG", "STATUS", "RANGE", "REMOVE", "STOPLOS", "SAMPLE",
               "RESET", "HELP")


def test_plugin_loads_runs_once_per_second_and_prints_help(plugin_run):
    out, _ = plugin_run("loading")
    running = next(ln for ln in out["plugins"].splitlines() if "running" in ln.lower())
    assert "MARLSA" in running
    for sub in SUBCOMMANDS:
        assert f"MARLSA {sub}" in out["help"], sub
    # Once per simulated second, both at DT 1 and at BlueSky's default DT 0.05.
    for dt in ("1.0", "0.05"):
        run = out[f"dt_{dt}"]
        assert run["simt"] == pytest.approx(10.0)
        assert run["ticks"] == 10
        assert run["row"]["sim_time_s"] == pytest.approx(10.0)
        assert run["warnings"] == []
    # DT 0.3 does not divide 1 s: BlueSky's timer fires every 0.9 s; the metrics count real time and it says so.
    odd = out["dt_0.3"]
    assert odd["ticks"] == 11
    assert odd["row"]["sim_time_s"] == pytest.approx(9.9)
    assert odd["warnings"] == ["dt"]
    reso = out["reso"]
    assert "policy mvp loaded" in reso["loaded"] and reso["before_on"] == "OFF"
    assert (reso["on"], reso["after_reset"], reso["next_cycle"], reso["off"]) == ("MVP", "OFF", "MVP", "OFF")


def test_advisories_change_cas_in_the_advised_direction_within_the_envelope(plugin_run):
    out, _ = plugin_run("advise")
    step_kt = 5.0
    # EC35, always decrease: CAS falls by up to the 5 kt step a second (the EC35 follows it fully), to a hover.
    dec = [row[0] for row in out["dec"]]
    drops = [a[0] - b[0] for a, b in zip(dec, dec[1:], strict=False) if b[0] > 1.0]
    assert drops and all(3.0 <= d <= step_kt + 0.05 for d in drops), drops
    for cas, target in dec[:-1]:
        assert target == pytest.approx(max(cas - step_kt, 0.0), abs=0.05) or target == 0.0
    assert all(target >= 0.0 for _, target in dec)
    assert dec[-1][0] == pytest.approx(0.0, abs=0.5), "hovers: a target near 0 must not be read as a Mach number"
    # EC35, always increase: CAS rises by up to 5 kt a second, the target never above vmax.
    vmax = out["limits"]["inc"]["D1"][1]
    inc = [row[0] for row in out["inc"]]
    rises = [b[0] - a[0] for a, b in zip(inc, inc[1:], strict=False) if b[1] < vmax - 1e-6]
    assert rises and all(3.0 <= r <= step_kt + 0.05 for r in rises), rises
    assert all(target <= vmax + 1e-6 for _, target in inc)
    assert max(target for _, target in inc) == pytest.approx(vmax)
    # A320 (fixed-wing), always decrease: advised down to its stall-side limit and no further; said once.
    vmin = out["limits"]["dec"]["F1"][0]
    a320 = [row[1] for row in out["dec"]]
    assert vmin > 100.0
    assert all(target >= vmin - 1e-6 for _, target in a320)
    assert a320[-1][0] == pytest.approx(vmin, abs=1.0)
    said = [m for m in out["dec_messages"] if "cannot fly below" in m]
    assert len(said) == 1 and "A320" in said[0] and "F1" in said[0], out["dec_messages"]
    assert not any("advisory cycle failed" in m for m in out["dec_messages"] + out["inc_messages"])


def test_each_removal_rule_fires_and_is_counted_by_cause(plugin_run):
    out, tmp_path = plugin_run("removals")
    gone = out["gone"]
    # Destination: 2.2 km at ~100 kt is about 43 s.
    assert 35 <= gone["R_DEST"] <= 55
    # Vectored away: LNAV off far from the last waypoint is not an arrival (and its ETA is not yet due).
    assert "R_VEC" in out["left"]
    # ETA: first-seen time + route length / desired TAS + 20 min.
    for cs, desired_kt in (("R_ETA", 100.0), ("R_DES", 900.0)):
        f = out["first"][cs]
        deadline = 1.0 + f["remaining_m"] / (desired_kt * KT_TO_MPS * f["tas"] / f["cas"]) + 1200.0
        assert gone[cs] == pytest.approx(deadline, abs=1.5), (cs, gone[cs], deadline)
    # NMAC: both removed within a second of closing to 500 ft (3.3 km at 2 x 101.5 kt TAS, about 31 s).
    assert gone["N1"] == gone["N2"] and 25 <= gone["N1"] <= 35
    assert {"V1", "V2"} <= set(out["left"])
    with open(tmp_path / "removals.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert int(row["removed_destination"]) == 1
    assert int(row["removed_eta"]) == 2
    assert int(row["removed_nmac"]) == 2
    assert int(row["nmacs"]) == 1
    assert int(row["aircraft"]) == 8 and int(row["density"]) == 8
    assert not any("advisory cycle failed" in m for m in out["messages"])


def test_metrics_match_a_hand_count_and_the_log_has_every_aircraft_every_second(plugin_run):
    out, tmp_path = plugin_run("metrics")
    # Hand count: parallel tracks offset by y, closing at v: in LoS while the along-track gap is within
    # sqrt(r_pz^2 - y^2), so for 2 sqrt(r_pz^2 - y^2) / v seconds (ticks once a second: +-1).
    dx, dy = out["rel_m"]
    closing_mps = sum(out["gs_mps"])
    half_m = math.sqrt(R_PZ_M**2 - dy**2)
    expected_s = 2.0 * half_m / closing_mps
    assert abs(dy - 3 * NM_TO_M) < 10.0 and expected_s == pytest.approx(141.5, abs=1.5)
    assert out["first_los_s"][0] == pytest.approx(1.0 + (dx - half_m) / closing_mps, abs=1.0)
    with open(tmp_path / "metrics.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert "metrics written" in out["metrics_reply"]
    assert float(row["los_time_s"]) == pytest.approx(expected_s, abs=1.0)
    assert int(row["nmacs"]) == 0
    assert int(row["density"]) == 4 and int(row["aircraft"]) == 4
    # L1 flies 100 kt against a desired 80 kt (outside the 10 kt tolerance); the other three adhere.
    assert float(row["speed_adherence"]) == pytest.approx(0.75, abs=1e-9)
    assert float(row["sim_time_s"]) == pytest.approx(600.0)
    assert {k for k in row if k.startswith("removed_")} >= {"removed_destination", "removed_eta", "removed_nmac"}

    with open(tmp_path / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == advisor.LOG_COLUMNS
    times = sorted({float(r["time_s"]) for r in rows})
    assert times == [float(t) for t in range(1, 601)]
    assert len(rows) == 4 * len(times)
    l1 = [r for r in rows if r["callsign"] == "L1"]
    assert {r["action"] for r in l1} == {"1"}
    assert float(l1[0]["desired_cas_mps"]) == pytest.approx(80 * KT_TO_MPS, abs=1e-3)
    assert float(l1[0]["cas_mps"]) == pytest.approx(100 * KT_TO_MPS, abs=1e-2)
    east = [float(r["east_m"]) for r in l1]
    speeds = [b - a for a, b in zip(east, east[1:], strict=False)]
    assert min(speeds) == pytest.approx(max(speeds), abs=0.15), "a fixed origin: east grows by the ground speed"
    assert {r["removed"] for r in rows} == {""}


def test_bad_input_gets_a_clear_message_and_the_simulation_goes_on(plugin_run):
    out, tmp_path = plugin_run("bad_input")
    replies = out["replies"]

    def reply(line):
        text = replies[line]
        elapsed, ntraf = replies[line + " @"]
        assert elapsed == pytest.approx(3.0) and ntraf == 2, f"{line}: the simulation must go on"
        return text

    assert "unknown subcommand 'FROBNICATE'" in reply("MARLSA FROBNICATE")
    for line in ("MARLSA DESIRED", "MARLSA DESIRED A1", "MARLSA METRICS", "MARLSA LOG", "MARLSA POLICY",
                 "MARLSA RANGE"):
        assert "missing arguments. Usage: MARLSA" in reply(line), line
    assert "too many arguments" in reply("MARLSA DESIRED A1 100 200")
    assert "'fast' is not a speed in kt" in reply("MARLSA DESIRED A1 fast")
    assert "outside 0..1000 kt" in reply("MARLSA DESIRED A1 -5")
    assert "no aircraft ZZ999" in reply("MARLSA DESIRED ZZ999 100")
    assert "not a distance in NM" in reply("MARLSA RANGE far")
    assert "must be a positive" in reply("MARLSA RANGE -3")
    assert "expected ON or OFF" in reply("MARLSA REMOVE MAYBE")
    assert "unknown subcommand 'NOPE'" in reply("MARLSA HELP NOPE")
    # Bad checkpoints: each says why, and the policy before stays.
    for name, why in (("missing", "no policy checkpoint"), ("junk", "not a readable safetensors file"),
                      ("torn", "not valid JSON"), ("two", "another architecture")):
        text = reply(f"MARLSA POLICY {tmp_path}/{name}")
        assert why in text and "keeping policy none" in text, text
    assert "MARLSA LOG failed" in reply(f"MARLSA LOG {tmp_path}/good.json/x.csv")
    assert "desired CAS of A1 set to 90 kt" in reply("MARLSA DESIRED A1,90")
    assert "loaded" in reply(f"MARLSA POLICY {tmp_path}/good")
    assert out["policy"] == str(tmp_path / "good")
    assert out["desired_a1"] == pytest.approx(90.0)
    # Then a real network advises both aircraft (the B744 within its envelope) for a minute, without failing.
    assert not any("advisory cycle failed" in m for m in out["after"]), out["after"]
    assert out["ntraf"] == 2 and out["ticks"] >= 60


QUIRKS_SCN = [
    "# a scenario from an old Mac, with commands for plugins that are not loaded",
    "00:00:00.00>DT 1",
    "00:00:00.00>CRE K1 EC35 0 0 90 1000 100",
    "00:00:00.00>CRE K2 A320 1 0 90 FL100 250",
    "00:00:00.00>SSD ALL",
    "00:00:00.00>TRAFGEN START",
    "00:00:00.00>WINDGFS ON",
    "00:00:00.00>NOSUCHCOMMAND 1 2 3",
    "00:00:01.00>MARLSA DESIRED K1 90",
    "00:00:02.00>MARLSA BOGUS",
    "00:00:03.00>MARLSA STATUS",
]


def test_scenario_with_cr_line_endings_and_other_plugins_commands(plugin_run):
    out, _ = plugin_run("quirks")
    assert "Opened" in out["ic"]
    assert out["ids"] == ["K1", "K2"]
    assert out["simt"] == pytest.approx(120.0) and out["ticks"] == 120
    text = "\n".join(out["messages"])
    assert "desired CAS of K1 set to 90 kt" in text
    assert "unknown subcommand 'BOGUS'" in text
    assert "MARLSA: policy fixed-0, advisories on, 2 aircraft" in text
    assert "advisory cycle failed" not in text
    assert out["warnings"] == ["envelope:A320"]


def test_case_c_early_termination_removes_aircraft_stopped_in_los(plugin_run):
    out, tmp_path = plugin_run("stop_in_los")
    replies = out["replies"]
    assert "stopped in LoS on" in replies["on"] and "stopped in LoS off" in replies["off"]
    assert "seed 7" in replies["sample_on"] and "most likely" in replies["sample_off"]
    assert "expected ON or OFF" in replies["bad"] and "not an integer" in replies["bad_seed"]
    # Decelerating from 100 kt at about 3.5 kt/s: a stop within about 30 s, both in the same second.
    assert set(out["gone"]) == {"S1", "S2"} and out["gone"]["S1"] == out["gone"]["S2"] <= 45
    assert out["left"] == ["H1", "H2"] and max(out["cas"].values()) < 1.0  # rule off: hovering on
    with open(tmp_path / "stop.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert int(row["removed_stopped_in_los"]) == 2 and int(row["nmacs"]) == 0
    assert float(row["hover_share"]) > 0.0
    assert not any("advisory cycle failed" in m for m in out["messages"])


@pytest.fixture(scope="module")
def plugin_run(bluesky_workdir, tmp_path_factory):
    """The BlueSky sections of this module, run once in one process (one start-up instead of six);
    ``plugin_run(name)`` gives a section's results and the folder its files are in."""
    out = tmp_path_factory.mktemp("plugin")
    scn = out / "quirks.scn"
    scn.write_bytes("\r".join(QUIRKS_SCN).encode() + b"\r")  # CR line endings only
    results = run_sections("plugin", workdir=bluesky_workdir, out=out, timeout_s=300, scn=str(scn))

    def get(name):
        result = results.get(name, {})
        assert "error" not in result, result["error"]
        return result, out

    return get


# --- the headless server -----------------------------------------------------------------------------------

def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _bluesky_command() -> list[str]:
    exe = Path(sys.executable).parent / "bluesky"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "bluesky"]


def test_headless_server_runs_a_scenario_with_marlsa_and_is_stopped(tmp_path, bluesky_workdir):
    workdir = tmp_path / "headless"
    recv, send = _free_ports(2)
    prep = subprocess.run([sys.executable, "-m", "marl_sa.adapter.sim", "--prepare-workdir", str(workdir),
                           "--ports", str(recv), str(send)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert prep.returncode == 0, prep.stderr
    assert "bluesky --headless --workdir" in prep.stdout
    cache = bluesky_workdir / "cache" / "navdata.p"
    if cache.exists():  # the session's navdata cache spares the node a rebuild
        (workdir / "cache").mkdir(exist_ok=True)
        shutil.copy(cache, workdir / "cache" / "navdata.p")
    metrics = tmp_path / "metrics.csv"
    scn = tmp_path / "headless.scn"
    scn.write_text("\n".join([
        "00:00:00.00>FF",
        "00:00:00.00>DT 1",
        "00:00:00.00>CRE H1 EC35 0 0 90 1000 100",
        f"00:00:00.00>CRE H2 EC35 {3 / 60} {10 / 60} 270 1000 100",
        "00:00:00.00>MARLSA STATUS",
        f"00:03:00.00>MARLSA METRICS {metrics}",
    ]) + "\n")
    log = open(tmp_path / "server.log", "w")  # noqa: SIM115 - read after the server is gone
    proc = subprocess.Popen([*_bluesky_command(), "--headless", "--workdir", str(workdir), "--scenfile", str(scn)],
                            stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.monotonic() + 60.0
        while not metrics.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
    finally:
        # The server does not exit after the scenario: stop its process group (server and nodes) ourselves.
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
        log.close()
    output = (tmp_path / "server.log").read_text()
    assert metrics.exists(), output[-3000:]
    with open(metrics) as f:
        (row,) = list(csv.DictReader(f))
    assert float(row["sim_time_s"]) == pytest.approx(180.0, abs=1.0)
    assert int(row["aircraft"]) == 2 and float(row["los_time_s"]) > 0
    assert "Successfully loaded plugin MARLSA" in output
    assert "MARLSA: policy none, advisories off, 2 aircraft" in output  # stack replies reach the terminal
    assert _group_gone(proc.pid, within_s=10.0), "a BlueSky process outlived the stop"


def _group_gone(pgid: int, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def test_attach_keeps_the_bluesky_this_process_started(monkeypatch):
    """The plugin attaches in every BlueSky; where marl_sa started it, that one stays, and it is not marked
    shared (a held Simulation keeps its guard)."""
    started = object()
    monkeypatch.setattr(sim, "_bs", started)
    monkeypatch.setattr(sim, "_shared", False)
    assert sim.attach() is started
    assert sim._shared is False


def test_arguments_are_split_as_bluesky_splits_them():
    assert advisor.split_args("DESIRED KL204,250") == ["DESIRED", "KL204", "250"]
    assert advisor.split_args("  DESIRED  KL204 , 250 ") == ["DESIRED", "KL204", "250"]
    assert advisor.split_args('LOG "my runs/log 1.csv"') == ["LOG", "my runs/log 1.csv"]
    assert advisor.split_args(r"POLICY C:\runs\best") == ["POLICY", r"C:\runs\best"]
    assert advisor.split_args("") == []
    host = advisor.Host()
    ok, text = host.command("")
    assert ok and all(f"MARLSA {sub}" in text for sub in SUBCOMMANDS)
    ok, text = host.command("help desired")
    assert ok and text == advisor.HELP["DESIRED"]
    assert host.command("nope") == (False, "MARLSA: unknown subcommand 'nope'; one of " + ", ".join(advisor.HELP)
                                    + ". Type MARLSA for help")


def _snapshot_at(lat_deg, lon_deg, heading_deg, speed_mps=100.0):
    import numpy as np

    from marl_sa.core import geo

    n = len(lat_deg)
    lat0, lon0 = float(np.mean(lat_deg)), float(np.mean(lon_deg))
    east, north = geo.latlon_to_enu(lat_deg, lon_deg, lat0, lon0)
    h = np.radians(heading_deg)
    z, one = np.zeros(n), np.ones(n)
    return Snapshot(0.0, tuple(f"A{k}" for k in range(n)), ("EC35",) * n, lat_deg, lon_deg,
                        np.stack([east, north], 1), z, speed_mps * np.stack([np.sin(h), np.cos(h)], 1), heading_deg,
                        one, one, z, one, z.astype(bool), z.astype(int), z.astype(int), (), (), lat0, lon0)


def test_local_view_keeps_distances_and_headings_true_over_a_continent():
    import numpy as np

    from marl_sa.core.units import EARTH_RADIUS_M

    rng = np.random.default_rng(1)
    lat, lon = 51.0 + rng.uniform(-6, 6, 150), 5.0 + rng.uniform(-6, 6, 150)
    hdg = rng.uniform(0, 360, 150)
    snap = _snapshot_at(lat, lon, hdg)
    view = advisor.local_view(snap, snap.centre_lat_deg, snap.centre_lon_deg)
    i, j = np.triu_indices(len(lat), 1)
    p1, p2 = np.radians(lat[i]), np.radians(lat[j])
    hav = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(np.radians(lon[j] - lon[i]) / 2) ** 2
    true_m = 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(hav))
    near = true_m < 60 * NM_TO_M  # the pairs the policy and the metrics look at
    rel = lambda pos: np.hypot(*(pos[i] - pos[j]).T)[near] / true_m[near] - 1  # noqa: E731
    assert np.abs(rel(view.pos_m)).max() < 0.005
    assert np.abs(rel(snap.pos_m)).max() > 0.05, "the plain equirectangular offsets are that far off"
    # Heading and velocity turned onto the grid: a step along the heading goes where the heading points.
    step_lat = lat + np.degrees(1000 * np.cos(np.radians(hdg)) / EARTH_RADIUS_M)
    step_lon = lon + np.degrees(1000 * np.sin(np.radians(hdg)) / (EARTH_RADIUS_M * np.cos(np.radians(lat))))
    moved = advisor.local_view(_snapshot_at(step_lat, step_lon, hdg), snap.centre_lat_deg, snap.centre_lon_deg)
    d = moved.pos_m - view.pos_m
    grid_deg = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    vel_deg = np.degrees(np.arctan2(view.vel_mps[:, 0], view.vel_mps[:, 1]))
    for got in (view.heading_deg, vel_deg):
        assert np.abs((got - grid_deg + 180) % 360 - 180).max() < 0.05
    np.testing.assert_allclose(np.hypot(*view.vel_mps.T), 100.0)


def test_sampled_advisories_are_seeded_draws_and_greedy_ones_the_argmax():
    import numpy as np
    import torch

    from marl_sa.rl.policy import PolicyConfig, make_policy

    torch.manual_seed(0)
    cfg = PolicyConfig(layers=1, d_model=32, heads=4, ffn=64)
    net = advisor.NetworkAdvisor(make_policy(cfg), "test", cfg=cfg, threads=1)
    rng = np.random.default_rng(0)
    n, k = 400, 3

    class Tick:
        callsigns = tuple(f"A{i}" for i in range(n))
        ownship = rng.normal(0.0, 20.0, (n, 2)).astype(np.float32)
        intruders = rng.normal(0.0, 5000.0, (n, k, 7)).astype(np.float32)
        mask = np.ones((n, k), bool)

    with torch.inference_mode():
        logits, _ = net.model(torch.from_numpy(Tick.ownship), torch.from_numpy(Tick.intruders),
                              torch.from_numpy(Tick.mask))
    greedy = net.actions(Tick)
    np.testing.assert_array_equal(greedy, logits.argmax(-1).numpy())
    net.sample(7)
    first = net.actions(Tick)
    net.sample(7)
    np.testing.assert_array_equal(net.actions(Tick), first)  # the same seed, the same draws
    assert (first != greedy).any() and set(first.tolist()) == {0, 1, 2}  # a near-uniform new policy
    net.sample(None)
    np.testing.assert_array_equal(net.actions(Tick), greedy)
