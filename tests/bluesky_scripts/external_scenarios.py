"""The BlueSky side of tests/test_external_scenarios.py: each scenario of ``ARGS["jobs"]`` loaded with IC (after
``PLUGINS LOAD`` of the job's plugin, if any), at DT ``ARGS["dt_s"]`` (0: the file's own), a random-weight
transformer advising every aircraft through NetworkAdvisor until ``ARGS["sim_s"]``; what each run did, by job name.
"""

from __future__ import annotations

import time

import torch

from marl_sa.adapter import sim
from marl_sa.deploy import advisor
from marl_sa.rl.policy import PolicyConfig, make_policy
from tests.bluesky_scripts.harness import ARGS, BS, HOST, command, emit, run_sections, step


def main():
    torch.manual_seed(0)
    net = advisor.NetworkAdvisor(make_policy(PolicyConfig()), "random-transformer", deterministic=False)
    results = {}
    for job in ARGS["jobs"]:
        if job["load"]:
            command("PLUGINS LOAD " + job["load"])
        t0 = time.perf_counter()
        ic = command("IC " + job["path"])
        step()  # IC resets BlueSky (and MARLSA's metrics); the file's first commands run in this step
        if ARGS["dt_s"]:
            sim.stack(f"DT {ARGS['dt_s']}")
        HOST.advisor = net
        command("MARLSA ON")
        seen, most = set(), 0
        while BS.sim.simt < ARGS["sim_s"] - 1e-9:
            step()
            seen |= set(BS.traf.id)
            most = max(most, BS.traf.ntraf)
        messages = sim.take_messages()
        results[job["name"]] = dict(
            ic=ic, simt=BS.sim.simt, dt=BS.sim.simdt, ticks=HOST.ticks, seen=len(seen), most=most,
            warnings=sorted(HOST.warnings), row=HOST.metrics_row(), wall_s=time.perf_counter() - t0,
            marlsa=[m for m in messages if "MARLSA" in m], failed=[m for m in messages if "cycle failed" in m])
    emit(results=results)


if __name__ == "__main__":
    run_sections({"main": main})
