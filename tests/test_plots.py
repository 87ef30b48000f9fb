"""Figures from constructed inputs: an evaluation folder with a hand-made track, and training run folders.

No BlueSky here: the track is what the plugin's ``MARLSA LOG`` writes, built from known geometry, so the
closest approach and the loss-of-separation stretches are known exactly. (tests/test_evaluate.py draws a
track BlueSky really flew.)
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from marl_sa import plots
from marl_sa.core.geo import enu_to_latlon
from marl_sa.core.units import KT_TO_MPS, NM_TO_M

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_episode(out: Path, scenario: str = "cross", policy: str = "none") -> None:
    """Two aircraft crossing at right angles, B 2 NM behind: closest 2/sqrt(2) = 1.41 NM at t = 361 s."""
    v_mps = 100 * KT_TO_MPS
    rows = []
    for t in range(0, 800):
        for cs, (x0, y0, dx, dy) in {"A1": (-10.0, 0.0, 1, 0), "B1": (0.0, -12.0, 0, 1)}.items():
            e_m = x0 * NM_TO_M + dx * v_mps * t
            n_m = y0 * NM_TO_M + dy * v_mps * t
            lat, lon = enu_to_latlon(e_m, n_m, 0.0, 0.0)
            cas = v_mps if cs == "A1" else v_mps * (0.8 if 300 < t < 400 else 1.0)
            rows.append([f"{t:.2f}", cs, f"{e_m:.1f}", f"{n_m:.1f}", f"{float(lat):.7f}", f"{float(lon):.7f}",
                         "457.2", f"{cas:.3f}", f"{v_mps:.3f}", -1, ""])
    track = out / "tracks" / policy / f"{scenario}.csv"
    track.parent.mkdir(parents=True)
    with open(track, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "callsign", "east_m", "north_m", "lat_deg", "lon_deg", "alt_m", "cas_mps",
                    "desired_cas_mps", "action", "removed"])
        w.writerows(rows)
    scn = out / f"{scenario}.scn"
    lines = []
    for cs, (a, b) in {"A1": ((-10, 0), (10, 0)), "B1": ((0, -12), (0, 10))}.items():
        (la0, lo0), (la1, lo1) = [enu_to_latlon(x * NM_TO_M, y * NM_TO_M, 0, 0) for x, y in (a, b)]
        lines += [f"00:00:00.00>CRE {cs} EC35 {float(la0):.7f} {float(lo0):.7f} 90 1500 100",
                  f"00:00:00.00>ADDWPT {cs} {float(la1):.7f} {float(lo1):.7f}"]
    scn.write_text("\n".join(lines) + "\n")
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["policy", "scenario", "case", "nmacs", "los_time_s", "speed_adherence",
                                          "density", "sim_time_s", "status", "path"])
        w.writeheader()
        w.writerow(dict(policy=policy, scenario=scenario, case="", nmacs=0, los_time_s=123, speed_adherence=0.9,
                        density=2, sim_time_s=800, status="ok", path=str(scn)))


def test_episode_separation_and_routes_from_a_constructed_track(tmp_path):
    write_episode(tmp_path)
    ep, tag = plots.load_episode(tmp_path, "cross")
    assert tag == "none" and ep.callsigns == ["A1", "B1"]
    assert len(ep.routes_nm) == 2
    # No header, so the origin is the tracks' mean position; routes and tracks share it.
    a1 = ep.callsign == "A1"
    np.testing.assert_allclose(ep.routes_nm[0][0], [ep.east_nm[a1][0], ep.north_nm[a1][0]], atol=1e-6)
    np.testing.assert_allclose(np.diff(ep.routes_nm[0], axis=0), [[20, 0]], atol=1e-3)
    sep = plots.separation(ep)
    d_nm, i, j = sep.closest
    v_nm_s = 100 / 3600
    # relative position (10 - v t, -12 + v t): closest at v t = 11, d = sqrt(2) NM
    assert d_nm == pytest.approx(math.sqrt(2), abs=v_nm_s)
    assert ep.time_s[i] == pytest.approx(11 / v_nm_s, abs=1)
    # LoS while 2 (u - 11)^2 + 2 <= 25 for u = v t: |u - 11| <= sqrt(11.5)
    t = np.arange(800)
    expected = int(np.count_nonzero(np.abs(v_nm_s * t - 11) <= math.sqrt(11.5)))
    assert int(sep.los[ep.callsign == "A1"].sum()) == pytest.approx(expected, abs=1)
    assert not sep.nmac.any()


def test_episode_png_and_gif(tmp_path):
    write_episode(tmp_path)
    assert plots.main(["episode", str(tmp_path), "cross", "--gif", "--frames", "12"]) == 0
    png = tmp_path / "plots" / "none" / "cross.png"
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 20_000
    gif = png.with_suffix(".gif")
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 12


def test_episode_errors_are_one_line(tmp_path, capsys):
    write_episode(tmp_path)
    assert plots.main(["episode", str(tmp_path), "nope"]) == plots.EXIT_USAGE
    assert "no track of 'nope'" in capsys.readouterr().err
    other = tmp_path / "tracks" / "mvp"
    other.mkdir()
    (other / "cross.csv").write_text((tmp_path / "tracks" / "none" / "cross.csv").read_text())
    assert plots.main(["episode", str(tmp_path), "cross"]) == plots.EXIT_USAGE
    assert "choose one with --policy" in capsys.readouterr().err


def write_run(folder: Path, policy: str | None, layers: int, returns: list[float], seed: int) -> Path:
    folder.mkdir(parents=True)
    if policy is not None:
        (folder / "config.json").write_text(json.dumps({"policy": policy, "layers": layers, "seed": seed}))
    with open(folder / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["update", "env_steps", "lambda_return", "entropy"])
        for k, r in enumerate(returns):
            w.writerow([k, 100 * k, r, 1.1 * math.exp(-k / 50)])
    return folder


def test_ema_and_configurations(tmp_path):
    np.testing.assert_allclose(plots.ema(np.array([1.0, 2.0, 3.0]), 0.5), [1.0, 1.5, 2.25])
    np.testing.assert_allclose(plots.ema(np.array([np.nan, 4.0, np.nan, 0.0]), 0.5), [np.nan, 4.0, 4.0, 2.0])
    a = write_run(tmp_path / "x", "transformer", 2, [0.0], 0)
    b = write_run(tmp_path / "attention-s3", None, 1, [0.0], 3)
    c = write_run(tmp_path / "y", "attention", 1, [0.0], 1)
    assert plots.configuration(a) == ("transformer-2", "2-layer transformer")
    assert plots.configuration(b) == ("attention", "attention")
    assert plots.configuration(c) == ("attention", "pure attention")
    # Runs trained on different backends are different configurations, not seeds of one.
    cfg = json.loads((a / "config.json").read_text())
    (a / "config.json").write_text(json.dumps(dict(cfg, backend="fast")))
    assert plots.configuration(a) == ("transformer-2@fast", "2-layer transformer, fast backend")
    # So are runs with the signed ownship feature, and runs started from another run's weights.
    (a / "config.json").write_text(json.dumps(dict(cfg, backend="fast", signed_speed_deviation=True,
                                                   alpha_conflict=0.5, init_from="checkpoints/transformer-1/policy")))
    key, label = plots.configuration(a)
    assert key.startswith("transformer-2@fast+signed+alpha_conflict=0.5<")
    assert label == ("2-layer transformer, fast backend, signed speed deviation, alpha_conflict 0.5, "
                     "from transformer-1")
    # And runs whose updates cut the env-seconds into other environments x seconds.
    (a / "config.json").write_text(json.dumps(dict(cfg, envs=64, horizon=512)))
    assert plots.configuration(a) == ("transformer-2/64x512", "2-layer transformer, 64 envs x 512 s")
    (a / "config.json").write_text(json.dumps(dict(cfg, envs=8, horizon=4096)))
    assert plots.configuration(a) == ("transformer-2", "2-layer transformer")
    # And runs that set an open training choice, the look-ahead or the network's width otherwise; a run's
    # config.json holds every PPO field, and those left at their defaults say nothing.
    from dataclasses import asdict

    from marl_sa.rl.ppo import PPOConfig

    ppo = asdict(PPOConfig())
    (a / "config.json").write_text(json.dumps(dict(cfg, ppo=ppo, lookahead_s=120.0)))
    assert plots.configuration(a) == ("transformer-2", "2-layer transformer")
    (a / "config.json").write_text(json.dumps(dict(cfg, ppo=dict(ppo, value_norm=True), lookahead_s=90.0,
                                                   policy_config={"d_model": 64, "layers": 2})))
    assert plots.configuration(a) == ("transformer-2+L=90+d_model=64+value_norm=True",
                                      "2-layer transformer, L 90 s, d_model 64, value_norm True")


def test_training_curves_png(tmp_path):
    rng = np.random.default_rng(0)
    runs = []
    for layers in (1, 2, 3):
        for seed in range(3):
            n = 200 - 20 * seed  # seeds of unequal length: the band covers the updates each reached
            returns = list(80 * (1 - np.exp(-np.arange(n) / 40)) / layers + rng.normal(0, 5, n))
            returns[5] = float("nan")  # an update without finished episodes
            runs.append(write_run(tmp_path / f"transformer-{layers}-s{seed}", "transformer", layers, returns, seed))
    out = tmp_path / "curves.png"
    assert plots.main(["curves", *map(str, runs), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 30_000
    assert plots.main(["curves", str(tmp_path / "missing"), "--out", str(out)]) == plots.EXIT_USAGE


def test_curves_input_errors_are_one_line(tmp_path, capsys):
    run = write_run(tmp_path / "run", "transformer", 1, [], 0)  # started, no update finished yet
    out = tmp_path / "c.png"
    assert plots.main(["curves", str(run), "--out", str(out)]) == plots.EXIT_USAGE
    assert "no update finished yet" in capsys.readouterr().err
    with open(run / "metrics.csv", "a") as f:
        f.write("1,100,x,1.0\n")
    assert plots.main(["curves", str(run), "--out", str(out)]) == plots.EXIT_USAGE
    assert "lambda_return" in capsys.readouterr().err
    for alpha in ("0", "3"):
        with pytest.raises(SystemExit):
            plots.main(["curves", str(run), "--out", str(out), "--alpha", alpha])
        assert "--alpha" in capsys.readouterr().err
    good = write_run(tmp_path / "good", "transformer", 1, [1.0, 2.0], 0)
    (tmp_path / "afile").write_text("")
    assert plots.main(["curves", str(good), "--out", str(tmp_path / "afile" / "c.png")]) == plots.EXIT_USAGE
    assert "cannot write" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("content, says", [
    (b"", "is empty"),  # killed before the header was written
    (b"update,env_steps,lambda_return,entropy\n", "no update finished yet"),
    (b"\xff\xfe\x00\x01", "not CSV text"),
])
def test_curves_on_an_empty_or_damaged_metrics_csv_say_so_in_one_line(tmp_path, capsys, content, says):
    run = write_run(tmp_path / "run", "transformer", 1, [], 0)
    (run / "metrics.csv").write_bytes(content)
    out = tmp_path / "c.png"
    assert plots.main(["curves", str(run), "--out", str(out)]) == plots.EXIT_USAGE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and says in err and str(run / "metrics.csv") in err, err
    assert not out.exists()


def test_the_cas_colour_scale_is_the_same_in_every_picture(tmp_path):
    write_episode(tmp_path / "slow", policy="none")
    write_episode(tmp_path / "fast", policy="tf")
    slow, _ = plots.load_episode(tmp_path / "slow", "cross")
    fast, _ = plots.load_episode(tmp_path / "fast", "cross")
    fast.cas_kt[:] = 130.0
    norms = [plots.cas_norm(ep) for ep in (slow, fast)]
    assert {(n.vmin, n.vmax) for n in norms} == {plots.CAS_SCALE_KT}
    fast.cas_kt[:] = 260.0  # an airliner scenario widens it, to a round number
    assert (plots.cas_norm(fast).vmin, plots.cas_norm(fast).vmax) == (0.0, 300.0)


def test_curves_skip_what_is_not_a_run_and_plot_against_env_seconds(tmp_path, capsys):
    runs = [write_run(tmp_path / f"transformer-1-s{s}", "transformer", 1, [1.0, 2.0, 3.0], s) for s in (0, 1)]
    (tmp_path / "README.md").write_text("# checkpoints\n")
    (tmp_path / "not-a-run").mkdir()
    out = tmp_path / "c.png"
    paths = [*map(str, runs), str(tmp_path / "README.md"), str(tmp_path / "not-a-run")]
    assert plots.main(["curves", *paths, "--out", str(out), "--x", "env-seconds"]) == plots.EXIT_OK
    assert "skipped 2 path(s) that are not run folders" in capsys.readouterr().err
    assert out.read_bytes()[:8] == PNG_MAGIC
    curves = plots.read_curves(runs[0])
    assert list(curves["env_steps"]) == [0.0, 100.0, 200.0]
