"""How long one MARLSA advisory cycle takes, for 20, 100 and 875 aircraft (a benchmark, not a test).

    python experiments/bench_plugin.py [--repeats 15] [--threads 1 2] [--workdir DIR] [--json out.json]

One cycle is ``Host.tick``: snapshot, the controller (metrics, removals, features), the policy, and the
CAS targets written back. It is timed alone (called directly, between BlueSky steps) with
- ``extract``: a stub that holds every speed but needs the features: state extraction and targets only;
- ``policy``: a random-weight 1-layer transformer of the paper's size (d 128, FFN 512, 16 heads) through
  ``NetworkAdvisor``, per torch thread count;
and BlueSky's own step (the plugin's cycle switched off) is timed apart, so that the last column is the wall
time of one simulated second: 1/DT steps plus one cycle. Removals are off so the traffic stays the same.

Scenes: 20 and 100 EC35s at random in one 30 NM sector (every aircraft sees every other: 100 sequences of
100 tokens), and ``0-demo-scenario.scn`` (airliners over Europe; its own DT 0.05, and DT 1 too): as written
(875 CREs over its timeline, about 405 aircraft in its first seconds) and with every command moved to 0 s
(its 873 distinct aircraft at once).
Targets (issue 3, this 2-core machine): 100 aircraft under 100 ms per cycle; 875 aircraft under 1 s of wall
time per simulated second, BlueSky's step included.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core import geo
from marl_sa.core.episode import HOLD
from marl_sa.core.units import NM_TO_M
from marl_sa.deploy import advisor

EXTERNAL = Path(os.environ.get("MARL_SA_EXTERNAL_SCENARIOS", "/work/shared/external-scenarios/bluesky"))
DEMO = EXTERNAL / "0-demo-scenario.scn"
TARGET_CYCLE_100_S = 0.100
TARGET_SIM_SECOND_875_S = 1.0


class HoldAll(advisor.Advisor):
    """Holds every speed, but asks for the features: the cycle without a network."""

    name = "hold"

    def actions(self, tick):
        return np.full(len(tick.callsigns), HOLD, dtype=np.int64)


def sector_commands(n: int, rng: np.random.Generator) -> list[str]:
    """n EC35s at random in a 30 NM sector at one altitude, random headings, 60 to 120 kt."""
    r_m = 30.0 * NM_TO_M * np.sqrt(rng.uniform(0.0, 1.0, n))
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    lat, lon = geo.enu_to_latlon(r_m * np.cos(a), r_m * np.sin(a), 0.0, 0.0)
    hdg, kt = rng.uniform(0.0, 360.0, n), rng.uniform(60.0, 120.0, n)
    return [f"CRE B{k:03d} EC35 {lat[k]:.6f} {lon[k]:.6f} {hdg[k]:.1f} 1000 {kt[k]:.1f}" for k in range(n)]


def all_at_once(scn: str) -> str:
    """The scenario with every command at 0 s and its DELs dropped: all 875 of its aircraft at once."""
    lines = []
    for line in scn.splitlines():
        stamp, sep, cmd = line.partition(">")
        if sep and not stamp.strip().startswith("#") and "DEL" not in cmd.upper().split():
            lines.append(f"00:00:00.00>{cmd}")
    return "\n".join(lines) + "\n"


def median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_scene(s: sim.Simulation, host: advisor.Host, name: str, dt_s: float, repeats: int,
                threads: list[int], net) -> dict:
    import torch

    host.command("REMOVE OFF")
    host.command("ON")
    snap = sim.snapshot()
    row = {"scene": name, "aircraft": snap.n, "dt_s": dt_s}
    cycle, host.tick = host.tick, (lambda dt_s=1.0: None)  # BlueSky alone: the plugin's cycle is skipped
    steps = max(1, round(1.0 / dt_s))
    row["bluesky_per_sim_s"] = median_s(lambda: [s.step() for _ in range(steps)], max(3, repeats // steps))
    host.tick = cycle
    row["snapshot_s"] = median_s(sim.snapshot, repeats)
    host.advisor = HoldAll()
    row["extract_s"] = median_s(host.tick, repeats)
    tick = host.tracker.update(sim.snapshot(), route_remaining_m=sim.route_remaining_m)
    row["max_intruders"] = int(tick.intruders.shape[1])
    host.advisor = net
    for n in threads:
        torch.set_num_threads(n)
        host.tick()  # warm-up at this thread count
        row[f"policy_{n}t_s"] = median_s(host.tick, repeats)
    assert not any(k.startswith("tick:") for k in host.warnings), host.warnings
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=15, help="cycles per measurement (median reported)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
    parser.add_argument("--workdir", type=Path, default=None, help="BlueSky workdir (default: a temporary one)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    parser.add_argument("--skip-demo", action="store_true", help="only the 20 and 100 aircraft sectors")
    args = parser.parse_args(argv)

    import torch

    from marl_sa.rl.policy import PolicyConfig, make_policy

    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="bench_plugin_")) / "bluesky"
    s = sim.Simulation(workdir)
    host = advisor.current_host()
    torch.manual_seed(0)
    net = advisor.NetworkAdvisor(make_policy(PolicyConfig(layers=1, d_model=128, ffn=512, heads=16)), "random")
    rng = np.random.default_rng(0)
    rows = []
    for n in (20, 100):
        s.reset(seed=0)
        sim.stack(*sector_commands(n, rng))
        s.step()
        rows.append(bench_scene(s, host, f"sector-{n}", 1.0, args.repeats, args.threads, net))
    if not args.skip_demo:
        at_once = workdir / "demo-at-once.scn"
        at_once.write_text(all_at_once(DEMO.read_text()))
        for label, path in (("0-demo", DEMO), ("0-demo at once", at_once)):
            for dt_s in (0.05, 1.0):
                s.reset(seed=0, settings=sim.SimSettings(dt_s=dt_s))
                sim.stack(f"IC {path}")
                s.step()
                sim.stack(f"DT {dt_s:g}")
                while s.time_s() < 3.0:  # its first commands take a few steps to apply (IC starts in INIT)
                    s.step()
                rows.append(bench_scene(s, host, f"{label} (DT {dt_s:g})", dt_s, max(5, args.repeats // 2),
                                        args.threads, net))
    sim.take_messages()
    print_table(rows, args.threads)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


def print_table(rows: list[dict], threads: list[int]) -> None:
    ms = lambda v: f"{1000.0 * v:.1f}"  # noqa: E731
    pol = [f"cycle+policy {n}t ms" for n in threads]
    head = ["scene", "aircraft", "max K", "BlueSky/sim-s ms", "snapshot ms", "cycle (extract) ms", *pol,
            "sim-s total ms", "target", "ratio"]
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; python {sys.version.split()[0]}")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        best = min(r[f"policy_{n}t_s"] for n in threads)
        total = r["bluesky_per_sim_s"] + best
        if r["scene"].startswith("0-demo"):
            target, value = TARGET_SIM_SECOND_875_S, total
            label = "< 1 s per sim-s"
        else:
            target, value = TARGET_CYCLE_100_S, best
            label = "< 100 ms per cycle"
        cells = [r["scene"], str(r["aircraft"]), str(r["max_intruders"]), ms(r["bluesky_per_sim_s"]),
                 ms(r["snapshot_s"]), ms(r["extract_s"]), *(ms(r[f"policy_{n}t_s"]) for n in threads),
                 ms(total), label, f"{value / target:.2f}"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
