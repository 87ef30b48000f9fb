"""The BlueSky side of tests/test_fastsim.py's `compare_with_plugin`, the evaluation's BlueSky path: the plan's
commands fed to the stack at their times, the MARLSA plugin advising (a table of advisories, or a policy loaded
with MARLSA POLICY), until every command is issued and the sky is empty; recorded into ``ARGS["out"]/bluesky.npz``.
"""

from __future__ import annotations

import time

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core import airspace
from marl_sa.core.episode import EpisodeRules
from marl_sa.deploy import advisor
from tests.bluesky_scripts.harness import ARGS, HOST, SIM, command, emit, run_sections, start
from tests.bluesky_scripts.recorder import Recorder, plan_from_json


def main():
    plan = plan_from_json(ARGS["plan"])
    start()
    HOST.cfg = EpisodeRules(**ARGS["controller"])
    if ARGS["policy"]:
        said = command("MARLSA POLICY " + ARGS["policy"])
        assert "keeping policy" not in said, said
    else:
        table = np.load(ARGS["table"])

        class Table(advisor.Advisor):
            name = "table"

            def actions(self, tick):
                return table[[int(cs[2:]) for cs in tick.callsigns], int(tick.time_s)]

        HOST.advisor = Table()
    HOST.enabled = True
    HOST.reset()
    rec = Recorder()
    rec.watch(HOST.tracker, features=True)
    cmds = [(f.spawn_time_s, c) for f in plan.flights for c in airspace.flight_commands(plan, f)]
    i, t_wall = 0, time.perf_counter()
    while True:
        while i < len(cmds) and cmds[i][0] <= SIM.time_s():
            sim.stack(cmds[i][1])
            i += 1
        SIM.step()
        snap = sim.snapshot(plan.centre_lat_deg, plan.centre_lon_deg)
        rec.state(snap)
        rec.steps.append(snap.time_s)
        if i == len(cmds) and snap.n == 0:
            break
    np.savez(ARGS["out"] + "/bluesky.npz", **rec.arrays())
    emit(episode=HOST.tracker.summary(), wall_s=time.perf_counter() - t_wall)


if __name__ == "__main__":
    run_sections({"main": main})
