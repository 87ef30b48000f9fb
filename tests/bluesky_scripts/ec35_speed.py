"""The BlueSky side of tests/test_fastsim.py's EC35 speed response: one EC35 on the route ``ARGS["wps"]``, its
selected CAS set to ``ARGS["schedule"]`` (second -> kt) as SPD writes it, flown until LNAV goes off; every second's
lat, lon, heading, TAS, CAS and LNAV emitted as ``rows``. Run with no plugins."""

from __future__ import annotations

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core import airspace
from tests.bluesky_scripts.harness import ARGS, BS, KT, SIM, emit, run_sections, step


def main():
    wps = np.array(ARGS["wps"])
    SIM.reset(0, sim.SimSettings(dt_s=1.0))
    flight = airspace.Flight("AC000", 0.0, wps, 100 * KT)
    sim.stack(*airspace.flight_commands(airspace.EpisodePlan("training", 0, 0, (wps,), (flight,)), flight))
    schedule = {int(k): v for k, v in ARGS["schedule"].items()}
    rows = []
    for k in range(3000):
        if k in schedule:
            BS.traf.selspd[0] = schedule[k] * KT  # the autopilot's selected speed, as SPD writes it (no guard)
            BS.traf.swvnavspd[0] = False
        step()
        tr = BS.traf
        rows.append([float(x) for x in (tr.lat[0], tr.lon[0], tr.hdg[0], tr.tas[0], tr.cas[0], tr.swlnav[0])])
        if not tr.swlnav[0]:
            break
    emit(rows=rows)


if __name__ == "__main__":
    run_sections({"main": main})
