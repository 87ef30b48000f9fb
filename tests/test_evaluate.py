"""The evaluation harness: real BlueSky in worker processes, the MARLSA plugin advising, hand counts.

One module-scoped batch (``batch``) evaluates ``none`` and ``mvp`` on hand-built scenarios: two EC35s
head-on (an NMAC), two crossing at right angles 3 NM off (LoS only), two merging onto one route at the
same time (a conflict MVP acts on), and broken files. The metrics are checked against counts computed
here from the geometry; everything else (summary, resume, CLI) reuses what that batch wrote.
Geometry sits on the equator, where BlueSky's kinematics and marl_sa.core.geo agree to metres.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest

from marl_sa import usage as USAGE
from marl_sa.core.geo import enu_to_latlon
from marl_sa.core.units import FT_TO_M, KT_TO_MPS, NM_TO_M, R_NMAC_M, R_PZ_M
from marl_sa.evaluation import cli as E
from marl_sa.evaluation import pool as POOL
from marl_sa.evaluation import results as RESULTS
from marl_sa.evaluation import runner as RUNNER
from marl_sa.evaluation import scn as SCN
from marl_sa.evaluation import tables as TABLES
from marl_sa.procs import clip

from .conftest import REPO, run_script

CAS_KT = 110.0
ALT_FT = 1500.0
TEST_PLUGINS = REPO / "tests" / "bluesky_scripts" / "plugins"  # BlueSky plugins the tests copy into a workdir


def isa_tas_mps(cas_mps: float, alt_m: float) -> float:
    """CAS to TAS in the ISA troposphere (the compressible formula BlueSky's aero.vcas2tas uses)."""
    p0, rho0, t0, lapse, r, g0 = 101325.0, 1.225, 288.15, 0.0065, 287.05287, 9.80665
    t = t0 - lapse * alt_m
    p = p0 * (t / t0) ** (g0 / (r * lapse))
    rho = p / (r * t)
    qdyn = p0 * ((1.0 + rho0 * cas_mps**2 / (7.0 * p0)) ** 3.5 - 1.0)
    return math.sqrt(7.0 * p / rho * ((1.0 + qdyn / p) ** (2.0 / 7.0) - 1.0))


TAS_MPS = isa_tas_mps(CAS_KT * KT_TO_MPS, ALT_FT * FT_TO_M)


def flight(callsign: str, t_s: float, points_nm: list[tuple[float, float]], cas_kt: float = CAS_KT) -> list[str]:
    """Scenario lines: create at the first point (east, north NM), fly to the others with LNAV."""
    pts = np.asarray(points_nm, dtype=float) * NM_TO_M
    lat, lon = enu_to_latlon(pts[:, 0], pts[:, 1], 0.0, 0.0)
    hdg = math.degrees(math.atan2(*(pts[1] - pts[0]))) % 360.0
    h, rem = divmod(t_s, 3600)
    stamp = f"{int(h):02d}:{int(rem // 60):02d}:{rem % 60:05.2f}>"
    lines = [f"{stamp}CRE {callsign} EC35 {lat[0]:.8f} {lon[0]:.8f} {hdg:.4f} {ALT_FT:.1f} {cas_kt:.4f}"]
    lines += [f"{stamp}ADDWPT {callsign} {la:.8f} {lo:.8f}" for la, lo in zip(lat[1:], lon[1:], strict=True)]
    return lines + [f"{stamp}LNAV {callsign} ON", f"{stamp}VNAV {callsign} OFF"]


HEADON_NM = 8.0  # each aircraft starts this far east / west of the meeting point
CROSS_L_NM, CROSS_OFF_NM = 6.0, 3.0  # crossing: A from 6 NM west, B from 9 NM south

SCENARIOS = {
    # Head-on along the equator: closing at 2 TAS, LoS from 5 NM apart until the NMAC removes both.
    "headon": flight("A1", 0, [(-HEADON_NM, 0), (HEADON_NM, 0)]) + flight("B1", 0, [(HEADON_NM, 0), (-HEADON_NM, 0)]),
    # Right angles, B 3 NM behind: closest approach 3 / sqrt(2) = 2.1 NM, no NMAC.
    "crossing": flight("A1", 0, [(-CROSS_L_NM, 0), (CROSS_L_NM, 0)])
    + flight("B1", 0, [(0, -CROSS_L_NM - CROSS_OFF_NM), (0, CROSS_L_NM)]),
    # Two routes 45 deg apart merging at the origin at the same moment, then one exit leg.
    "merge": flight("M1", 0, [(-12, 0), (0, 0), (12, 0)])
    + flight("M2", 0, [(-12 / math.sqrt(2), -12 / math.sqrt(2)), (0, 0), (12, 0)]),
    "bad_stamp": ["00:00:00.00>CRE X1 EC35 0.0 0.0 90 1500 110", "this line has no time stamp at all"],
    "bad_command": ["00:00:00.00>CRE X2 EC35 north south 90 1500 110"],
    "no_aircraft": ["00:00:00.00>ECHO nothing to fly here"],
    # Two aircraft created on one spot: BlueSky's MVP divides by their distance and makes their positions NaN.
    "coincident": ["00:00:00.00>CRE C1 EC35 0.0 0.0 90 1500 110", "00:00:00.00>CRE C2 EC35 0.0 0.0 0 1500 110"],
    "lat95": ["00:00:00.00>CRE P1 EC35 95.0 0.0 90 1500 110"],  # BlueSky takes any latitude
    # BlueSky flies a type its performance model does not know as a B744, without a word.
    "unknown_type": [line.replace(" EC35 ", " XYZ99 ") for line in flight("U1", 0, [(0, 0), (3, 0)])],
    # PCALL of a neighbour file: BlueSky would look for it in the harness's workdir.
    "caller": ["00:00:00.00>PCALL callee"],
    "callee": flight("K1", 0, [(0, 0), (3, 0)]),
    # The same block twice: the second CRE is refused, its ADDWPT would pile onto the first aircraft's route.
    "twice": flight("D1", 0, [(0, 0), (3, 0)]) * 2,
}


def write_scenarios(folder: Path, names=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names or SCENARIOS:
        text = "\n".join(["# hand-built for tests/test_evaluate.py", *SCENARIOS[name]]) + "\n"
        (folder / f"{name}.scn").write_text(text)
    # The head-on file again under another name: a reused BlueSky must give the same numbers.
    shutil.copy(folder / "headon.scn", folder / "headon_again.scn")
    return folder


def cli_args(**kw) -> Namespace:
    """What build_parser gives for these options (so tests call evaluate() in-process)."""
    argv = []
    for key, value in kw.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif isinstance(value, list | tuple):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    return E.build_parser().parse_args(argv)


@pytest.fixture(scope="module")
def batch(tmp_path_factory, bluesky_workdir):
    """none and mvp on every hand-built scenario, two workers."""
    root = tmp_path_factory.mktemp("evaluate")
    scen = write_scenarios(root / "scn")
    out = root / "out"
    t0 = time.perf_counter()
    console = io.StringIO()
    with contextlib.redirect_stdout(console):
        code = E.evaluate(cli_args(policy=["none", "mvp"], scenarios=[str(scen)], out=out, workers=2,
                                   bluesky_dir=bluesky_workdir))
    wall_s = time.perf_counter() - t0
    rows = {(r["policy"], r["scenario"]): r for r in RESULTS.read_rows(out / "episodes.csv")}
    return dict(code=code, out=out, scen=scen, rows=rows, wall_s=wall_s, console=console.getvalue())


def row(batch, policy, scenario):
    return batch["rows"][(policy, scenario)]


def ticks_where(distance_m, t_max_s: int = 5000) -> np.ndarray:
    """Whole seconds t >= 1 (the plugin's ticks: t s of flight since the creation at 0) with their distance."""
    t = np.arange(1, t_max_s + 1, dtype=float)
    return t, distance_m(t)


def test_every_row_is_written_and_the_good_files_are_ok(batch):
    assert batch["code"] == E.EXIT_FAILED  # the broken files are failed rows: the run says so in its exit status
    assert len(batch["rows"]) == 2 * (len(SCENARIOS) + 1)
    for policy in ("none", "mvp"):
        for name in ("headon", "headon_again", "crossing", "merge"):
            assert row(batch, policy, name)["status"] == "ok", row(batch, policy, name)
            assert row(batch, policy, name)["ended"] == "all_gone"
    with open(batch["out"] / "episodes.csv", newline="") as f:
        assert tuple(next(csv.reader(f))) == RESULTS.COLUMNS
    print(f"\nbatch of {len(batch['rows'])} episodes, 2 workers: {batch['wall_s']:.1f} s wall")


def test_headon_metrics_equal_the_hand_count(batch):
    r = row(batch, "none", "headon")
    # d(t) = 16 NM - 2 TAS t; LoS while d <= 5 NM, up to and including the first tick in NMAC (removal).
    t, d = ticks_where(lambda t: 2 * HEADON_NM * NM_TO_M - 2 * TAS_MPS * t)
    t_nmac = t[d <= R_NMAC_M][0]
    los_s = int(np.count_nonzero((d <= R_PZ_M) & (t <= t_nmac)))
    assert float(r["los_time_s"]) == pytest.approx(los_s, abs=1.0)
    assert int(r["nmacs"]) == 1
    assert int(r["removed_nmac"]) == 2 and int(r["removed_destination"]) == 0
    assert int(r["density"]) == 2 and int(r["aircraft"]) == 2
    assert float(r["speed_adherence"]) == 1.0
    assert float(r["sim_time_s"]) == pytest.approx(t_nmac, abs=1.0)
    assert (r["case"], r["seed"], r["index"]) == ("", "", "")  # a foreign file: no origin known


def test_crossing_metrics_equal_the_hand_count(batch):
    r = row(batch, "none", "crossing")
    # A at (-L + v t, 0), B at (0, -L - off + v t): d^2 = (L - v t)^2 + (L + off - v t)^2.
    L, off = CROSS_L_NM * NM_TO_M, CROSS_OFF_NM * NM_TO_M
    t, d = ticks_where(lambda t: np.hypot(L - TAS_MPS * t, L + off - TAS_MPS * t))
    los_s = int(np.count_nonzero(d <= R_PZ_M))
    # Analytically: sqrt(2 r^2 - off^2) / v, about 203 s.
    assert los_s == pytest.approx(math.sqrt(2 * R_PZ_M**2 - off**2) / TAS_MPS, abs=1.0)
    assert float(r["los_time_s"]) == pytest.approx(los_s, abs=1.0)
    assert int(r["nmacs"]) == 0 and int(r["removed_nmac"]) == 0
    assert int(r["removed_destination"]) == 2
    assert float(r["speed_adherence"]) == 1.0


def test_a_reused_bluesky_gives_the_same_numbers(batch):
    for policy in ("none", "mvp"):
        a, b = row(batch, policy, "headon"), row(batch, policy, "headon_again")
        for c in RESULTS.METRIC_COLUMNS:
            assert a[c] == b[c], (policy, c)


def test_merge_conflict_none_loses_separation_and_mvp_acts(batch):
    none, mvp = row(batch, "none", "merge"), row(batch, "mvp", "merge")
    assert float(none["los_time_s"]) > 0
    assert int(none["nmacs"]) == 1  # same speed, same distance to the merge point: they meet there
    assert float(none["speed_adherence"]) == 1.0
    assert (none["nmacs"], none["los_time_s"]) != (mvp["nmacs"], mvp["los_time_s"])
    assert float(mvp["speed_adherence"]) < 1.0  # MVP changed speeds


def test_broken_files_are_failed_rows_with_reasons(batch):
    for policy in ("none", "mvp"):
        stamp = row(batch, policy, "bad_stamp")["status"]
        assert stamp.startswith("failed: line 3: no time stamp"), stamp
        bad = row(batch, policy, "bad_command")["status"]
        assert bad.startswith("failed: line 2 'CRE X2 EC35 north south 90 1500 110'"), bad
        assert row(batch, policy, "no_aircraft")["status"].startswith("failed: the file created no aircraft "
                                                                      "(its commands: ECHO;")
        for name in ("bad_stamp", "bad_command", "no_aircraft", "lat95", "twice"):
            assert row(batch, policy, name)["nmacs"] == ""
        # Said on the console too, with what to do, not only in episodes.csv.
        assert f"{policy} bad_stamp: failed: line 3: no time stamp" in batch["console"]
    assert "--lenient" in batch["console"] and "--retry-failed" in batch["console"]


def test_a_state_no_simulation_can_have_fails_the_row_and_names_the_aircraft(batch):
    for policy in ("none", "mvp"):
        status = row(batch, policy, "lat95")["status"]
        assert status.startswith("failed: invalid state: P1 at 1 s has latitude 95 deg"), status
    # Under none the two meet as an NMAC and are removed; under mvp BlueSky's resolution makes them NaN.
    assert row(batch, "none", "coincident")["status"] == "ok" and row(batch, "none", "coincident")["nmacs"] == "1"
    status = row(batch, "mvp", "coincident")["status"]
    assert status.startswith("failed: invalid state: C1 at 1 s has latitude nan deg"), status


def test_an_unknown_aircraft_type_is_flown_with_a_warning(batch):
    for policy in ("none", "mvp"):
        r = row(batch, policy, "unknown_type")
        assert r["status"] == "ok"
        assert "aircraft type XYZ99 (first U1) is unknown to BlueSky's performance model, which flies it as a B744" \
            in r["warnings"], r["warnings"]
        assert "XYZ99" not in row(batch, policy, "callee")["warnings"]


def test_pcall_finds_the_callers_neighbour_file(batch):
    for policy in ("none", "mvp"):
        r = row(batch, policy, "caller")
        assert r["status"] == "ok" and r["aircraft"] == "1", r


def test_a_callsign_created_twice_fails_at_the_line_of_the_second(batch):
    for policy in ("none", "mvp"):
        status = row(batch, policy, "twice")["status"]
        assert status.startswith("failed: line 6: 'CRE D1 EC35 "), status  # line 1 is the comment
        assert "creates D1 again at the time of line 2: BlueSky refuses it (already exists)" in status


def test_repeats_are_dropped_in_one_pass():
    block = flight("D1", 0, [(0, 0), (3, 0)])
    commands, problems = SCN.parse_scn("\n".join(block * 20000))  # 80,000 lines
    assert not problems
    kept, refused, notes = SCN.drop_repeats(commands)
    assert [c.text for c in kept] == [c.text for c in commands[:4]]
    assert refused == [f"line 5: {clip(block[0][12:], 60)!r} creates D1 again at the time of line 1: BlueSky "
                       "refuses it (already exists) (19998 more such lines)"]
    assert notes[0].startswith("line 6: 'ADDWPT D1 ") and notes[0].endswith("(59996 more such lines)")
    # A callsign created again after a DEL, or later, is a new aircraft: BlueSky takes it.
    again = SCN.parse_scn("\n".join([block[0], "00:00:00.00>DEL D1", block[0], block[0].replace("00:00:00.00>",
                                                                                             "00:00:09.00>")]))[0]
    kept, refused, _ = SCN.drop_repeats(again)
    assert len(kept) == 4 and not refused


def test_a_files_own_resolution_is_switched_off_except_under_mvp(tmp_path):
    own = tmp_path / "own.scn"
    own.write_text("00:00:00.00>ASAS ON;RESO MVP\n00:00:00.00>CRE A EC35 0 0 90 1500 100\n")
    s = SCN.load_scenario(own)
    for policy, kept in (("none", False), ("mvp", True)):
        job = E._scenario_job(RESULTS.Policy(policy, policy), s, cli_args(policy=[policy], scenarios=[str(own)]), False,
                              tmp_path)
        texts = [t for _, _, t in job["commands"]]
        assert texts == (["ASAS ON;RESO MVP", "CRE A EC35 0 0 90 1500 100"] if kept else
                         ["ASAS ON;RESO MVP", "RESO OFF", "CRE A EC35 0 0 90 1500 100"])
        assert bool(job["file_warnings"]) is not kept
    on = E._scenario_job(RESULTS.Policy("none", "none"), s, cli_args(policy=["none"], scenarios=[str(own)],
                                                               file_reso="on"), False, tmp_path)
    assert [t for _, _, t in on["commands"]] == ["ASAS ON;RESO MVP", "CRE A EC35 0 0 90 1500 100"]


def test_tracks_are_written_per_policy(batch):
    track = batch["out"] / "tracks" / "mvp" / "merge.csv"
    with open(track, newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["callsign"] for r in rows} == {"M1", "M2"}
    assert float(rows[0]["time_s"]) == 1.0
    assert (batch["out"] / "tracks" / "none" / "headon.csv").exists()


def recompute_summary(rows: list[dict]) -> dict:
    """The table from episodes.csv, independently of marl_sa.evaluation.tables:
    {(case, bin, policy, metric): (mean, std)}."""
    def bin_of(case, density):
        edges = (3, 6) if case == "c" else (5, 10)
        labels = ("<=3", "4-6", "7+") if case == "c" else ("<=5", "6-10", "11+")
        return labels[0] if density <= edges[0] else labels[1] if density <= edges[1] else labels[2]

    # A bin is a property of the scenario: the plan's nominal density, else what none reached on it.
    none_density = {(r["case"], r["scenario"]): r["density"] for r in rows if r["policy"] == "none"
                    and r["status"] == "ok"}
    groups: dict = {}
    for r in rows:
        if r["status"] != "ok":
            continue
        d = int(float(r.get("nominal_density") or none_density.get((r["case"], r["scenario"]), r["density"])))
        for key in ((r["case"], bin_of(r["case"], d)), (r["case"], "Average"), ("overall", "Average")):
            for metric in ("nmacs", "speed_adherence", "los_time_s"):
                groups.setdefault((*key, r["policy"], metric), []).append(float(r[metric]))
    return {k: (float(np.mean(v)), float(np.std(v))) for k, v in groups.items()}


def check_summary_csv(out: Path, rows: list[dict]) -> int:
    expected = recompute_summary(rows)
    with open(out / "summary.csv", newline="") as f:
        table = list(csv.DictReader(f))
    checked = 0
    for t in table:
        case = "overall" if t["environment"] == "Overall" else t["case"]
        for policy in {r["policy"] for r in rows}:
            for metric in ("nmacs", "speed_adherence", "los_time_s"):
                got = t[f"{policy}/{metric}_mean"]
                want = expected.get((case, t["density"], policy, metric))
                if want is None:
                    assert got == "" and t[f"{policy}/episodes"] == "0"
                    continue
                assert float(got) == pytest.approx(want[0], rel=1e-5, abs=1e-9)
                assert float(t[f"{policy}/{metric}_std"]) == pytest.approx(want[1], rel=1e-5, abs=1e-9)
                checked += 1
    assert checked == len(expected)
    return checked


def test_summary_of_the_batch_agrees_with_episodes(batch):
    rows = RESULTS.read_rows(batch["out"] / "episodes.csv")
    check_summary_csv(batch["out"], rows)
    md = (batch["out"] / "summary.md").read_text()
    assert "| Other | ≤5 | 8/7 |" in md  # ok files of none / of mvp (coincident fails under mvp), density <= 2
    assert "11 failed episode(s)" in md


def test_summary_bins_and_means_agree_on_every_bin(tmp_path):
    """Rows in every bin of every case, several policies: summary.csv against an independent recount."""
    rng = np.random.default_rng(7)
    rows = []
    for k in range(120):
        case = ("training", "a", "b", "c", "")[k % 5]
        for policy in ("none", "mvp", "tf-1"):
            r = {c: "" for c in RESULTS.COLUMNS}
            r.update(policy=policy, scenario=f"s{k}", case=case, status="ok" if k % 17 else "failed: x",
                     density=str(int(rng.integers(1, 21))), nmacs=str(int(rng.integers(0, 3))),
                     los_time_s=f"{rng.uniform(0, 5000):.1f}", speed_adherence=f"{rng.uniform():.4f}")
            rows.append(r)
    TABLES.write_summary(tmp_path, rows)
    assert check_summary_csv(tmp_path, rows) > 100
    bin_of = TABLES.density_bin
    assert bin_of("c", 3) == "<=3" and bin_of("c", 4) == "4-6" and bin_of("c", 7) == "7+"
    assert bin_of("a", 5) == "<=5" and bin_of("a", 10) == "6-10" and bin_of("a", 11) == "11+"
    text = (tmp_path / "summary.md").read_text()
    table = [ln for ln in text.splitlines() if ln.startswith("| ")]
    assert table[0].startswith("| Environment | Density | Episodes | none NMACs | none Speed Adher.")
    assert [ln.split("|")[2].strip() for ln in table[2:6]] == ["≤5", "6-10", "11+", "Average"]
    assert table[-1].startswith("| Overall | Average |")
    # Every policy has the same episodes in a bin, and the table says how bins were made.
    for ln in table[2:]:
        assert "/" not in ln.split("|")[3], ln
    assert "Density bins by the density policy none reached on the file" in text
    # The paper's formats: 3 decimals for NMACs and adherence, whole seconds of LoS.
    cells = table[-1].split("|")[4:7]
    assert re.fullmatch(r" \d+\.\d{3} ± \d+\.\d{3} ", cells[0]) and re.fullmatch(r" \d+ ± \d+ ", cells[2]), cells


def test_resume_skips_what_is_done(batch, tmp_path, bluesky_workdir):
    out = tmp_path / "out"
    shutil.copytree(batch["out"], out)
    before = (out / "episodes.csv").read_text()
    scen = batch["scen"]
    extra = tmp_path / "extra"
    extra.mkdir()
    shutil.copy(scen / "crossing.scn", extra / "crossing_later.scn")
    code = E.evaluate(cli_args(policy=["none"], scenarios=[str(scen), str(extra)], out=out, workers=1,
                               bluesky_dir=bluesky_workdir))
    assert code == E.EXIT_FAILED  # the batch's failed rows are still in the folder
    after = (out / "episodes.csv").read_text()
    assert after.startswith(before)
    new = list(csv.DictReader(after[len(before):].splitlines(), fieldnames=RESULTS.COLUMNS))
    assert [(r["policy"], r["scenario"]) for r in new] == [("none", "crossing_later")]
    assert new[0]["los_time_s"] == row(batch, "none", "crossing")["los_time_s"]
    check_summary_csv(out, RESULTS.read_rows(out / "episodes.csv"))


def test_a_torn_last_row_is_dropped_on_resume(tmp_path):
    path = tmp_path / "episodes.csv"
    path.write_text(",".join(RESULTS.COLUMNS) + "\n" + ",".join(["none", "", "s1"] + [""] * (len(RESULTS.COLUMNS) - 3))
                    + "\nnone,,s2,a")
    rows, f = RESULTS.open_rows(path, retry_failed=False)
    f.close()
    assert [r["scenario"] for r in rows] == ["s1"]
    assert path.read_text().endswith("\n") and "s2" not in path.read_text()


def run_cli(*args: str, timeout_s: float = 180.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "marl_sa.evaluate", *args], capture_output=True, text=True,
                          timeout=timeout_s, env=env, cwd=REPO)


def test_missing_checkpoint_fails_fast_with_one_line(tmp_path):
    t0 = time.perf_counter()
    proc = run_cli("--policy", "none", str(tmp_path / "nope.safetensors"), "--scenarios", str(tmp_path),
                   "--out", str(tmp_path / "out"))
    assert proc.returncode == USAGE.EXIT_USAGE
    assert proc.stderr.count("\n") == 1 and "no checkpoint at" in proc.stderr
    assert not (tmp_path / "out").exists()
    assert time.perf_counter() - t0 < 15.0  # no BlueSky was started


def test_a_policy_bluesky_cannot_load_is_refused_in_the_parent_without_torch(tmp_path):
    """Truncated, another hash, bad JSON, shapes of another config, not a checkpoint: each one line, exit 2, in
    well under a second, nothing written, no BlueSky started, and torch never imported."""
    from .test_policy_file import SAYS, refusals

    bad = refusals(tmp_path)
    out = tmp_path / "out"
    args = {"good": str(REPO / "checkpoints" / "transformer-1"), "bad": [(n, f"{n}={p}") for n, p in bad],
            "out": str(out)}
    result = run_script("policy_refusals", cwd=REPO, args=args, timeout_s=120)  # fails on a non-zero exit
    assert result["torch"] is False
    for name, path in bad:
        code, err, wall_s = result["said"][name]
        assert code == USAGE.EXIT_USAGE and len(err.strip().splitlines()) == 1, (name, err)
        assert err.startswith(f"error: --policy {name}: ") and SAYS[name] in err, (name, err)
        assert str(Path(path).parent) in err, (name, err)  # it names the file
        assert wall_s < 1.0, (name, wall_s)
    assert not out.exists()


def test_cli_cases_shortcut_time_limit_a_network_and_a_broken_policy(tmp_path, bluesky_workdir):
    """--cases generates files into OUT/scenarios; a route-less aircraft runs to --time-limit; a trained-format
    checkpoint advises through the plugin; one the plugin cannot load, though its files pass the parent's
    checks, is reported, with no rows, while the other policies run."""
    from marl_sa.rl import checkpoint
    from marl_sa.rl.policy import PolicyConfig, make_policy

    cfg = PolicyConfig(layers=1, d_model=32, heads=4, ffn=64)
    run = tmp_path / "transformer-1-s0"
    run.mkdir()
    checkpoint.save_policy(run / "policy", make_policy(cfg), cfg)
    loiter = tmp_path / "loiter.scn"
    loiter.write_text("00:00:00.00>CRE L1 EC35 0.0 0.0 90 1500 100\n")
    # Heads that do not divide d_model: the shapes and the hash are right, only PolicyConfig (torch's side) refuses.
    _, header = checkpoint.save_policy(tmp_path / "garbage", make_policy(cfg), cfg)
    header.write_text(header.read_text().replace('"heads": 4', '"heads": 5'))
    out = tmp_path / "out"
    proc = run_cli("--policy", "none", str(run), str(tmp_path / "garbage.safetensors"), "--cases", "c",
                   "--episodes", "1", "--seed", "3", "--scenarios", str(loiter), "--time-limit", "120",
                   "--workers", "1", "--out", str(out), "--bluesky-dir", str(bluesky_workdir))
    assert proc.returncode == E.EXIT_FAILED, proc.stderr
    assert "policy garbage could not be loaded" in proc.stderr
    said = proc.stderr.split("policy garbage could not be loaded")[1]
    assert "must be divisible by heads (5)" in said and "keeping policy" not in said
    assert said.rstrip().endswith("Restore it or retrain."), said  # the hint whole, not clipped
    assert (out / "scenarios" / "c_3_0.scn").exists()
    rows = {(r["policy"], r["scenario"]): r for r in RESULTS.read_rows(out / "episodes.csv")}
    assert sorted(rows) == [(p, s) for p in ("none", "transformer-1-s0") for s in ("c_3_0", "loiter")]
    c = rows[("none", "c_3_0")]
    assert (c["case"], c["seed"], c["index"]) == ("c", "3", "0")
    for r in rows.values():
        assert r["status"] == "ok" and r["ended"] == "time_limit", r
        assert float(r["sim_time_s"]) == pytest.approx(120.0, abs=1.0)
    # Case (c)'s early termination is on for its files only; a network's advisories are its most likely ones.
    assert {s: r["stop_in_los"] for (_, s), r in rows.items()} == {"c_3_0": "on", "loiter": "off"}
    assert {p: r["actions"] for (p, _), r in rows.items()} == {"none": "", "transformer-1-s0": "greedy"}
    with open(out / "tracks" / "transformer-1-s0" / "loiter.csv", newline="") as f:
        actions = {r["action"] for r in csv.DictReader(f)}
    assert actions and actions <= {"0", "1", "2"}  # the network advised every second
    assert (out / "summary.md").exists()


def test_policy_tags_and_scenario_discovery(tmp_path):
    run = tmp_path / "transformer-1-s0"
    run.mkdir()
    (run / "policy.safetensors").write_text("x")
    (run / "policy.json").write_text("{}")
    ps = E.resolve_policies(["none", str(run / "policy.safetensors"), f"best={run}"])
    assert [p.tag for p in ps] == ["none", "transformer-1-s0", "best"]
    assert ps[2].spec == str((run / "policy.safetensors").resolve())
    assert E.resolve_checkpoint(str(run / "policy")) == (run / "policy.safetensors").resolve()
    with pytest.raises(USAGE.UsageError, match="both be called"):
        E.resolve_policies(["none", "none"])
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        (tmp_path / d / "x_1.scn").write_text("00:00:00.00>ECHO hi\n")
    (tmp_path / "a" / "UPPER.SCN").write_text("00:00:00.00>ECHO hi\n")
    assert {p.name for p in SCN.find_scenarios([str(tmp_path / "a")])} == {"x_1.scn", "UPPER.SCN"}
    with pytest.raises(USAGE.UsageError, match="both called 'x_1'"):
        SCN.find_scenarios([str(tmp_path / "a"), str(tmp_path / "b" / "*.scn")])


def test_parse_scn_reads_as_bluesky_does():
    text = ("# comment\n00:00:10.00>B 1\n\n00:00:05.00>A 1 # trailing comment\r0:01:00.5>C \\\n  continued here\n"
            "short\nno stamp here at all\n")
    commands, problems = SCN.parse_scn(text)
    assert [(c.time_s, c.text, c.line_no) for c in commands] == [(5.0, "A 1", 4), (10.0, "B 1", 2),
                                                                 (60.5, "C continued here", 5)]
    assert problems == ["line 8: no time stamp HH:MM:SS.ss> in 'no stamp here at all'"]


def test_generated_files_know_their_origin_and_time_limit(tmp_path):
    from marl_sa.core import airspace

    plan = airspace.plan_episode("a", 0, 3)
    path = tmp_path / airspace.scn_filename("a", 0, 3)
    path.write_text(airspace.to_scn(plan))
    s = SCN.load_scenario(path)
    assert (s.case, s.seed, s.index) == ("a", 0, 3)
    assert SCN.time_limit_s(s, None) == math.ceil(airspace.expected_duration_s(plan) + 25 * 60)
    renamed = tmp_path / "b_7_2.scn"
    renamed.write_text("00:00:00.00>ECHO hi\n")
    s = SCN.load_scenario(renamed)
    assert (s.case, s.seed, s.index) == ("b", 7, 2) and SCN.time_limit_s(s, None) == SCN.DEFAULT_TIME_LIMIT_S


def test_merge_puts_folders_side_by_side(batch, tmp_path):
    out = tmp_path / "merged"
    code = E.main(["merge", str(batch["out"]), str(batch["out"]), "--out", str(out), "--rename", "mvp=MVP"])
    assert code == E.EXIT_OK
    rows = RESULTS.read_rows(out / "episodes.csv")
    assert len(rows) == 2 * len(batch["rows"])
    assert {r["policy"] for r in rows} == {"none", "MVP"}
    check_summary_csv(out, rows)
    head = (out / "summary.md").read_text()
    assert "none NMACs" in head and "MVP NMACs" in head


@pytest.mark.slow
def test_ctrl_c_leaves_a_valid_episodes_csv(tmp_path, bluesky_workdir):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "marl_sa.evaluate", "--policy", "none", "--cases", "a",
                             "--episodes", "6", "--workers", "2", "--out", str(out),
                             "--bluesky-dir", str(bluesky_workdir)], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(RESULTS.read_rows(out / "episodes.csv")) < 1:
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == E.EXIT_INTERRUPTED, err
    rows = RESULTS.read_rows(out / "episodes.csv")
    assert 1 <= len(rows) < 6 and all(r["status"] == "ok" for r in rows)
    assert (out / "summary.csv").exists()
    check_summary_csv(out, rows)


def test_the_plot_command_draws_a_replayed_episode(batch, tmp_path):
    png = tmp_path / "merge.png"
    proc = subprocess.run([sys.executable, "-m", "marl_sa.plots", "episode", str(batch["out"]), "merge",
                           "--policy", "mvp", "--out", str(png)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(REPO)), cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_files_that_set_up_bluesky_resolution_get_a_bluesky_of_their_own(tmp_path):
    """BlueSky's reset leaves MVP's RMETHH/RMETHV behind: such files run alone in a fresh worker."""
    own = tmp_path / "own.scn"
    own.write_text("00:00:00.00>ASAS ON;RESO MVP\n00:00:00.00>CRE A EC35 0 0 90 1500 100\n")
    plain = tmp_path / "plain.scn"
    plain.write_text("00:00:00.00>CRE A EC35 0 0 90 1500 100\n")
    args = cli_args(policy=["none"], scenarios=[str(tmp_path)])
    none = RESULTS.Policy("none", "none")
    jobs = {p.stem: E._scenario_job(none, SCN.load_scenario(p), args, False, tmp_path) for p in (own, plain)}
    assert jobs["own"]["fresh"] and not jobs["plain"]["fresh"]
    fresh, used, alone = (POOL.Worker(k, None, None) for k in range(3))
    used.episodes = 1
    alone.episodes, alone.ran_alone = 1, True
    assert fresh.fits(jobs["own"]) and fresh.fits(jobs["plain"])
    assert not used.fits(jobs["own"]) and used.fits(jobs["plain"])
    assert not alone.fits(jobs["own"]) and not alone.fits(jobs["plain"])


def crash_and_hang_batch(tmp_path, monkeypatch):
    """The arguments of a one-worker run over a file that crashes its BlueSky, one that hangs it and a good
    one, with the hang guard short and a progress report every step (the row says where it stopped)."""
    workdir = tmp_path / "bluesky"
    (workdir / "plugins").mkdir(parents=True)
    shutil.copy(TEST_PLUGINS / "testfaults.py", workdir / "plugins")
    scen = tmp_path / "scn"
    scen.mkdir()
    (scen / "a_crash.scn").write_text("00:00:05.00>CRASH\n")
    (scen / "b_hang.scn").write_text("00:00:05.00>HANG\n")
    write_scenarios(scen, ["headon"])
    monkeypatch.setattr(POOL, "WALL_GUARD_BASE_S", 20.0)
    monkeypatch.setattr(RUNNER, "PROGRESS_S", 0.0)
    return cli_args(policy=["none"], scenarios=[str(scen / n) for n in ("a_crash.scn", "b_hang.scn", "headon.scn")],
                    out=tmp_path / "out", workers=1, plugins="TESTFAULTS", bluesky_dir=workdir, time_limit=60)


@pytest.mark.slow
def test_a_crashing_or_hanging_worker_is_a_failed_row_and_the_rest_go_on(tmp_path, monkeypatch):
    code = E.evaluate(crash_and_hang_batch(tmp_path, monkeypatch))
    assert code == E.EXIT_FAILED
    rows = {r["scenario"]: r for r in RESULTS.read_rows(tmp_path / "out" / "episodes.csv")}
    assert rows["a_crash"]["status"].startswith("failed: the worker process died (exit code 3)")
    assert rows["b_hang"]["status"].startswith("failed: hung: its simulated time did not advance for 2")
    assert rows["b_hang"]["status"].endswith("(simulated 5 of 60 s when last heard of)")
    assert rows["headon"]["status"] == "ok"


@pytest.mark.slow
def test_a_slow_but_advancing_worker_is_not_hung(tmp_path, monkeypatch):
    # A large file can take minutes of wall time; what makes a worker hung is simulated time that stands still.
    workdir = tmp_path / "bluesky"
    (workdir / "plugins").mkdir(parents=True)
    shutil.copy(TEST_PLUGINS / "testslow.py", workdir / "plugins")
    scen = tmp_path / "scn"
    scen.mkdir()
    (scen / "slow.scn").write_text("00:00:00.00>SLOW\n" + "\n".join(flight("S1", 0, [(0, 0), (30, 0)])) + "\n")
    monkeypatch.setattr(POOL, "WALL_GUARD_BASE_S", 1.5)
    monkeypatch.setattr(RUNNER, "PROGRESS_S", 0.3)
    code = E.evaluate(cli_args(policy=["none"], scenarios=[str(scen)], out=tmp_path / "out", workers=1,
                               plugins="TESTSLOW", bluesky_dir=workdir, time_limit=30))
    rows = RESULTS.read_rows(tmp_path / "out" / "episodes.csv")
    assert code == E.EXIT_OK and rows[0]["status"] == "ok", rows[0]["status"]
    assert rows[0]["ended"] == "time_limit" and float(rows[0]["wall_s"]) > 3 * POOL.WALL_GUARD_BASE_S



def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state first), None when gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _running(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] != "Z"


def _cpu_s(pid: int) -> float:
    fields = _stat(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK") if fields else 0.0


def _children(pid: int) -> list[int]:
    return [int(p.name) for p in Path("/proc").iterdir()
            if p.name.isdigit() and (f := _stat(int(p.name))) and int(f[1]) == pid and f[0] != "Z"]


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table in /proc")
def test_killing_the_evaluation_leaves_no_worker_running(tmp_path, bluesky_workdir):
    scen = tmp_path / "scn"
    scen.mkdir()
    (scen / "long.scn").write_text("\n".join(flight("L1", 0, [(0, 0), (600, 0)])) + "\n")  # about 5 h simulated
    proc = subprocess.Popen([sys.executable, "-m", "marl_sa.evaluate", "--policy", "none", "--scenarios", str(scen),
                             "--out", str(tmp_path / "out"), "--workers", "1", "--bluesky-dir", str(bluesky_workdir),
                             "--time-limit", "20000"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any(_cpu_s(w) > 3.0 for w in workers):  # BlueSky is flying
            workers = _children(proc.pid)
            time.sleep(0.2)
        assert any(_cpu_s(w) > 3.0 for w in workers), "no worker got going"
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(map(_running, workers)):
            time.sleep(0.1)
        assert not [w for w in workers if _running(w)], "a worker outlived the killed evaluation"
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)


@pytest.mark.slow
def test_none_is_none_on_a_file_that_switches_mvp_on(tmp_path, bluesky_workdir):
    scen = tmp_path / "scn"
    write_scenarios(scen, ["merge", "headon"])
    for name in ("headon", "headon_again"):
        (scen / f"{name}.scn").unlink()
    (scen / "merge_reso.scn").write_text("00:00:00.00>ASAS ON;RESO MVP\n" + "\n".join(SCENARIOS["merge"]) + "\n")
    rows = {}
    for file_reso in ("off", "on"):
        out = tmp_path / file_reso
        E.evaluate(cli_args(policy=["none"], scenarios=[str(scen)], out=out, workers=1, bluesky_dir=bluesky_workdir,
                            file_reso=file_reso))
        rows[file_reso] = {r["scenario"]: r for r in RESULTS.read_rows(out / "episodes.csv")}
    off, on = rows["off"]["merge_reso"], rows["on"]["merge_reso"]
    assert "line 1 'ASAS ON;RESO MVP': the file's own conflict resolution is switched off under policy none" \
        in off["warnings"]
    assert off["los_time_s"] == rows["off"]["merge"]["los_time_s"]  # none flies as if the file had no RESO
    assert "BlueSky's own conflict resolution (RESO MVP) is on under policy none" in on["warnings"]
    assert float(on["los_time_s"]) < float(off["los_time_s"])  # kept, MVP acts


@pytest.mark.parametrize("flags", [["--time-limit", "inf"], ["--time-limit", "1e308"], ["--time-limit", "1e9"],
                                   ["--time-limit", "nan"], ["--workers", "100000"], ["--episodes", "1000000000"]])
def test_unbounded_flags_are_one_line_and_write_nothing(tmp_path, capsys, flags):
    out = tmp_path / "out"
    code = E.main(["--policy", "none", "--cases", "a", "--out", str(out), *flags])
    err = capsys.readouterr().err
    assert code == USAGE.EXIT_USAGE and len(err.strip().splitlines()) == 1 and flags[0] in err, err
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table in /proc")
def test_kill_anywhere_then_resume_gives_every_row_once_and_no_orphans(tmp_path, bluesky_workdir):
    scen = write_scenarios(tmp_path / "scn", ["headon", "crossing", "merge"])
    for k in range(6):
        shutil.copy(scen / "crossing.scn", scen / f"crossing_{k}.scn")
    cmd = [sys.executable, "-m", "marl_sa.evaluate", "--policy", "none", "mvp", "--scenarios", str(scen), "--out",
           str(tmp_path / "out"), "--workers", "2", "--bluesky-dir", str(bluesky_workdir), "--no-tracks"]
    rng = np.random.default_rng(7)
    kills, orphans = 0, []
    for _ in range(5):
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(2.0, 12.0)))  # anywhere from the workers' start to the last rows
        workers = _children(proc.pid)
        if proc.poll() is None:
            proc.kill()
            kills += 1
        proc.wait()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(map(_running, workers)):
            time.sleep(0.1)
        orphans += [w for w in workers if _running(w)]
    final = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert final.returncode == E.EXIT_OK, final.stderr
    rows = RESULTS.read_rows(tmp_path / "out" / "episodes.csv")
    keys = [(r["policy"], r["scenario"]) for r in rows]
    n_files = len(list(scen.glob("*.scn")))
    assert len(keys) == len(set(keys)) == 2 * n_files and all(r["status"] == "ok" for r in rows)
    assert not orphans, f"{len(orphans)} workers outlived their killed evaluation"
    print(f"\n{kills} kills, every one of the {len(keys)} rows once, no orphans")


def synthetic_rows(policies: dict[str, float], n: int = 200, seeds=("",), rng=None) -> list[dict]:
    """ok rows of case a: speed_adherence = the policy's level + N(0, 0.1) noise shared by scenario."""
    rng = rng or np.random.default_rng(3)
    noise = rng.normal(0.0, 0.1, n)
    rows = []
    for policy, level in policies.items():
        for seed in seeds:
            for k in range(n):
                r = {c: "" for c in RESULTS.COLUMNS}
                r.update(policy=policy, weights_seed=seed, scenario=f"a_0_{k}", case="a", status="ok",
                         nominal_density=str(1 + k % 20), density=str(1 + (k * 7) % 20), nmacs="0",
                         los_time_s=f"{100 + 10 * k % 50}", speed_adherence=f"{level + noise[k]:.6f}")
                rows.append(r)
    return rows


def test_bootstrap_interval_covers_the_mean_at_its_nominal_width():
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 2.0, 400)
    lo, hi = TABLES.bootstrap_ci([x.tolist()], np.random.default_rng(1))
    half = 1.96 * x.std() / math.sqrt(x.size)
    assert lo < x.mean() < hi and (hi - lo) / 2 == pytest.approx(half, rel=0.15)
    # Seeds that disagree widen the interval beyond the episodes' own spread.
    seeds = [(x[:100] + shift).tolist() for shift in (-1.0, 0.0, 1.0)]
    lo3, hi3 = TABLES.bootstrap_ci(seeds, np.random.default_rng(1))
    pooled = np.concatenate(seeds)
    assert hi3 - lo3 > 2 * 1.96 * pooled.std() / math.sqrt(pooled.size)


def test_summary_bins_by_nominal_density_and_pools_weight_seeds(tmp_path):
    rows = synthetic_rows({"none": 0.5}) + synthetic_rows({"tf": 0.7}, seeds=("0", "1", "2"))
    TABLES.write_summary(tmp_path, rows)
    check_summary_csv(tmp_path, rows)
    table = list(csv.DictReader(open(tmp_path / "summary.csv", newline="")))
    avg = next(t for t in table if t["case"] == "a" and t["density"] == "Average")
    assert avg["basis"] == "nominal" and avg["none/episodes"] == "200" and avg["tf/episodes"] == "600"
    assert avg["tf/seeds"] == "3" and avg["none/seeds"] == "1"
    lo, mean, hi = (float(avg[f"tf/speed_adherence_{k}"]) for k in ("ci_low", "mean", "ci_high"))
    assert lo < mean < hi
    text = (tmp_path / "summary.md").read_text()
    assert "Weight seeds: none 1, tf 3." in text and "nominal density" in text


def test_summary_intervals_do_not_depend_on_the_order_of_the_rows(tmp_path):
    """episodes.csv is in the order the workers finished: the same rows in another order (another policy first
    among them) give the same intervals, to the byte."""
    rng = np.random.default_rng(11)
    rows = synthetic_rows({"none": 0.5}, n=60) + synthetic_rows({"tf": 0.7}, n=60, seeds=("0", "1", "2"))
    for r in rows:
        r.update(nmacs=str(int(rng.integers(0, 3))), los_time_s=f"{rng.uniform(0, 3000):.1f}")
    shuffled = [rows[i] for i in rng.permutation(len(rows))]
    first = next(i for i, r in enumerate(shuffled) if r["policy"] != rows[0]["policy"])
    shuffled.insert(0, shuffled.pop(first))  # the columns come in another order too
    tables = []
    for name, these in (("file", rows), ("shuffled", shuffled)):
        (tmp_path / name).mkdir()
        TABLES.write_summary(tmp_path / name, these)
        with open(tmp_path / name / "summary.csv", newline="") as f:
            tables.append(list(csv.DictReader(f)))
    intervals = [c for c in tables[0][0] if c.endswith(("_ci_low", "_ci_high"))]
    assert len(intervals) == 2 * 2 * len(TABLES.METRICS)
    assert [[t[c] for c in intervals] for t in tables[1]] == [[t[c] for c in intervals] for t in tables[0]]
    assert len({t["tf/speed_adherence_ci_low"] for t in tables[0]} - {""}) > 1  # intervals there to differ


def test_compare_gives_the_paired_difference_with_its_interval(tmp_path, capsys):
    rows = synthetic_rows({"tf": 0.7, "none": 0.5}, seeds=("",))
    RESULTS.write_rows(tmp_path / "episodes.csv", rows)
    assert E.main(["compare", str(tmp_path), "tf", "none"]) == E.EXIT_OK
    out = capsys.readouterr().out
    diff = list(csv.DictReader(open(tmp_path / "compare-tf-vs-none.csv", newline="")))
    overall = diff[-1]
    # The shared per-scenario noise cancels in the pairing: the difference is exactly 0.2 with no spread.
    assert overall["pairs"] == "200" and float(overall["speed_adherence_diff"]) == pytest.approx(0.2, abs=1e-6)
    assert float(overall["speed_adherence_ci_high"]) - float(overall["speed_adherence_ci_low"]) < 1e-5
    assert "+0.200 [+0.200, +0.200]*" in out
    assert E.main(["compare", str(tmp_path), "tf", "mvp"]) == USAGE.EXIT_USAGE
    assert "has no policy 'mvp'; it has tf, none" in capsys.readouterr().err


def test_seeds_make_one_column_of_several_checkpoints(tmp_path):
    for s in ("0", "1"):
        (tmp_path / f"transformer-1-s{s}").mkdir()
        (tmp_path / f"transformer-1-s{s}" / "policy.safetensors").write_bytes(b"")
    pols = E.resolve_policies(["none", str(tmp_path / "transformer-1-s{seed}")], ["0", "1"])
    assert [(p.tag, p.seed, p.label) for p in pols] == [
        ("none", "", "none"), ("transformer-1", "0", "transformer-1-s0"), ("transformer-1", "1", "transformer-1-s1")]
    with pytest.raises(USAGE.UsageError, match="needs --seeds"):
        E.resolve_policies([str(tmp_path / "transformer-1-s{seed}")])
    with pytest.raises(USAGE.UsageError, match="no --policy path holds"):
        E.resolve_policies(["none"], ["0"])
    with pytest.raises(USAGE.UsageError, match="no checkpoint"):
        E.resolve_policies([str(tmp_path / "transformer-1-s{seed}")], ["0", "2"])


def test_the_fast_backend_refuses_what_it_cannot_fly(tmp_path, capsys):
    foreign = write_scenarios(tmp_path / "scn", ["crossing", "headon"])
    refusals = (("mvp", ["--cases", "a", "--episodes", "1"], "mvp is BlueSky's own resolution"),
                ("none", ["--scenarios", str(foreign)], "flies the files of python -m marl_sa.scenarios"))
    for policy, where, says in refusals:
        code = E.main(["--policy", policy, *where, "--backend", "fast", "--out", str(tmp_path / f"out-{policy}")])
        err = capsys.readouterr().err
        assert code == USAGE.EXIT_USAGE and says in err and len(err.strip().splitlines()) == 1, err


def test_device_reaches_the_fast_backend_and_bluesky_refuses_cuda(tmp_path, monkeypatch, capsys):
    import torch

    from marl_sa.evaluation import fast as evaluate_fast
    from marl_sa.rl.policy import DEVICES

    assert E.DEVICES == DEVICES
    flown = []
    monkeypatch.setattr(evaluate_fast, "fly", lambda model, plans, **kw: flown.append(
        (model is not None, len(plans), kw["device"])) or [])
    code = E.main(["--policy", "none", f"tf={REPO / 'checkpoints' / 'transformer-1'}", "--cases", "a", "--episodes",
                   "2", "--backend", "fast", "--device", "auto", "--crosscheck", "0", "--out", str(tmp_path / "fast")])
    assert code == E.EXIT_OK, capsys.readouterr().err
    assert sorted(flown) == [(False, 2, "auto"), (True, 2, "auto")]
    refusals = [(["--device", "cuda"], "inside the BlueSky plugin, on the CPU")]
    if not torch.cuda.is_available():
        refusals.append((["--device", "cuda", "--backend", "fast"], "sees no CUDA device"))
    for flags, says in refusals:
        out = tmp_path / "out"
        code = E.main(["--policy", "none", "--cases", "a", "--episodes", "1", "--out", str(out), *flags])
        err = capsys.readouterr().err
        assert code == USAGE.EXIT_USAGE and len(err.strip().splitlines()) == 1 and says in err, err
        assert not out.exists()


def _fast_and_bluesky(tmp_path, bluesky_workdir, policies, cases, episodes, crosscheck):
    out = tmp_path / "fast"
    code = E.main(["--policy", *policies, "--cases", cases, "--episodes", str(episodes), "--backend", "fast",
                   "--crosscheck", str(crosscheck), "--out", str(out), "--workers", "2",
                   "--bluesky-dir", str(bluesky_workdir)])
    return code, RESULTS.read_rows(out / "episodes.csv")


@pytest.mark.slow
def test_fast_backend_rows_and_a_bluesky_crosscheck_that_agrees(tmp_path, bluesky_workdir, capsys):
    code, rows = _fast_and_bluesky(tmp_path, bluesky_workdir, ["none"], "a", 3, 1)
    said = capsys.readouterr()
    assert code == E.EXIT_OK, said.err
    assert [r["backend"] for r in rows] == ["fast"] * 3 and all(r["status"] == "ok" for r in rows)
    assert "cross-check: 1 of 1 episodes agree with BlueSky" in said.out
    assert (tmp_path / "fast" / "summary.md").is_file()


@pytest.mark.slow
def test_fast_backend_agrees_with_bluesky_for_the_shipped_policy_on_every_case(tmp_path, bluesky_workdir, capsys):
    code, rows = _fast_and_bluesky(tmp_path, bluesky_workdir, ["tf=checkpoints/transformer-1", "none"], "a,b,c", 4, 8)
    said = capsys.readouterr()
    assert code == E.EXIT_OK, said.err
    assert len(rows) == 24 and "cross-check: 8 of 8 episodes agree with BlueSky" in said.out


def test_the_summary_columns_follow_the_policy_order_not_the_finish_order():
    from marl_sa.evaluation.cli import column_order

    rows = [{"policy": "tf"}, {"policy": "old"}, {"policy": "none"}, {"policy": "tf"}]
    assert column_order(["none", "tf", "never-flown"], rows) == ["none", "tf", "old"]
