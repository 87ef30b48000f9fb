"""The MARLSA plugin in a real BlueSky: the BlueSky side of tests/test_plugin.py, one section per test there."""

from __future__ import annotations

import json

import numpy as np

from marl_sa.adapter import sim
from marl_sa.core.episode import DECREASE, HOLD, INCREASE
from tests.bluesky_scripts.harness import (
    ARGS,
    BS,
    HOST,
    KT,
    SIM,
    Fixed,
    command,
    emit,
    run_sections,
    run_until,
    start,
    step,
)


def fly_noting_removals(until_s: float, seen: set[str]) -> tuple[dict[str, float], set[str]]:
    """Step to ``until_s``: the sim time at which each aircraft of ``seen`` (or created since) left, and those
    still flying."""
    gone: dict[str, float] = {}
    while BS.sim.simt < until_s:
        step()
        now = set(BS.traf.id)
        for cs in seen - now:
            gone[cs] = BS.sim.simt
        seen = now
    return gone, seen


def loading():
    emit(plugins=command("PLUGINS LIST"), help=command("MARLSA"))
    for dt in (1.0, 0.05, 0.3):
        start(dt_s=dt)
        sim.stack("CRE A1 EC35 0 0 90 1000 100")
        step(round(10.0 / dt))
        emit(**{f"dt_{dt}": dict(simt=BS.sim.simt, ticks=HOST.ticks, row=HOST.metrics_row(),
                                 warnings=sorted(HOST.warnings))})
    # The mvp baseline is BlueSky's own resolution: on with MARLSA ON, again after a reset, off with MARLSA OFF.
    start()
    reso = dict(loaded=command("MARLSA POLICY mvp"), before_on=sim.resolution_method())
    command("MARLSA ON")
    reso["on"] = sim.resolution_method()
    SIM.reset(0)  # BlueSky's reset switches its resolution off; MARLSA puts it back at its next cycle
    sim.stack("CRE A1 EC35 0 0 90 1000 100")
    reso["after_reset"] = sim.resolution_method()
    step(2)
    reso["next_cycle"] = sim.resolution_method()
    command("MARLSA OFF")
    reso["off"] = sim.resolution_method()
    emit(reso=reso)


def advise():
    def trace(n, callsigns):
        rows = []
        for _ in range(n):
            step()
            idx = {cs: k for k, cs in enumerate(BS.traf.id)}
            rows.append([[float(BS.traf.cas[idx[c]]) / KT, float(BS.traf.selspd[idx[c]]) / KT] for c in callsigns])
        return rows

    limits = {}
    for name, action, cre in (("dec", DECREASE, "CRE D1 EC35 0 0 90 1000 100;CRE F1 A320 1 0 90 FL100 250"),
                              ("inc", INCREASE, "CRE D1 EC35 0 0 90 1000 100")):
        start()
        command("MARLSA ON")
        HOST.advisor = Fixed(action)
        sim.stack(cre)
        step()
        callsigns = list(BS.traf.id)
        limits[name] = {cs: [float(BS.traf.perf.vmin[k]) / KT, float(BS.traf.perf.vmax[k]) / KT]
                        for k, cs in enumerate(callsigns)}
        sim.take_messages()
        emit(**{name: trace(100, callsigns), name + "_messages": sim.take_messages(),
                name + "_warnings": sorted(HOST.warnings)})
    emit(limits=limits)


def removals():
    start()  # advisories off: SPD keeps its say
    sim.stack(
        # destination: a 2.2 km route
        "CRE R_DEST EC35 0 0 90 1000 100", "ADDWPT R_DEST 0 0.02", "LNAV R_DEST ON",
        # vectored off its one-leg route (HDG switches LNAV off) 20 km before its end: not an arrival
        "CRE R_VEC EC35 1 0 90 1000 100", "ADDWPT R_VEC 1 0.2", "LNAV R_VEC ON",
        # expected arrival + 20 min: one slowed to a hover with SPD, one whose desired CAS is 900 kt
        "CRE R_ETA EC35 2 0 90 1000 100", "ADDWPT R_ETA 2 0.1", "LNAV R_ETA ON", "SPD R_ETA 0",
        "CRE R_DES EC35 3 0 90 1000 100", "ADDWPT R_DES 3 0.72", "LNAV R_DES ON", "MARLSA DESIRED R_DES 900",
        # NMAC: head-on at one altitude; and a pair passing 500 ft apart vertically (LoS, no NMAC)
        "CRE N1 EC35 4 0 90 1000 100", "CRE N2 EC35 4 0.03 270 1000 100",
        "CRE V1 EC35 5 0 90 1000 100", "CRE V2 EC35 5 0.03 270 1500 100",
    )
    step()
    first = {cs: dict(remaining_m=sim.route_remaining_m(cs), tas=float(BS.traf.tas[k]), cas=float(BS.traf.cas[k]))
             for k, cs in enumerate(BS.traf.id) if cs.startswith("R_")}
    sim.stack("HDG R_VEC 180")
    gone, seen = fly_noting_removals(1450, set(BS.traf.id))
    command(f"MARLSA METRICS {ARGS['out']}/removals.csv")
    emit(first=first, gone=gone, left=sorted(seen), messages=sim.take_messages(), row=HOST.metrics_row())


def metrics():
    start()
    command("MARLSA ON")
    HOST.advisor = Fixed(HOLD)
    emit(log_reply=command(f"MARLSA LOG {ARGS['out']}/log.csv"))
    off = 3.0 / 60.0  # 3 NM north
    sim.stack(
        "CRE L1 EC35 0 0 90 1000 100", f"CRE L2 EC35 {off} {20 / 60} 270 1000 100",
        # the same encounter 1500 ft apart vertically: never a loss of separation
        "CRE U1 EC35 2 0 90 1000 100", f"CRE U2 EC35 {2 + off} {20 / 60} 270 2500 100",
        "MARLSA DESIRED L1 80",
    )
    step()
    snap = SIM.snapshot()
    i, j = snap.index()["L1"], snap.index()["L2"]
    emit(rel_m=(snap.pos_m[j] - snap.pos_m[i]).tolist(), gs_mps=[float(np.hypot(*snap.vel_mps[k])) for k in (i, j)])
    los_s = []
    while BS.sim.simt < 600:
        step()
        if HOST.tracker.metrics.as_row()["los_time_s"] > len(los_s):
            los_s.append(BS.sim.simt)
    command("MARLSA LOG OFF")
    emit(metrics_reply=command(f"MARLSA METRICS {ARGS['out']}/metrics.csv"), first_los_s=los_s[:1])


def quirks():
    start()
    HOST.advisor = Fixed(DECREASE)
    command("MARLSA ON")
    emit(ic=command(f"IC {ARGS['scn']}"))
    run_until(120)
    emit(messages=sim.take_messages(), ids=sorted(BS.traf.id), ticks=HOST.ticks, simt=BS.sim.simt,
         row=HOST.metrics_row(), warnings=sorted(HOST.warnings))


def bad_input():
    from marl_sa.rl import checkpoint
    from marl_sa.rl.policy import PolicyConfig, make_policy
    out = ARGS["out"]
    cfg1, cfg2 = PolicyConfig(), PolicyConfig(layers=2)
    checkpoint.save_policy(f"{out}/good", make_policy(cfg1), cfg1)
    rng = np.random.default_rng(0)
    for name in ("junk", "torn"):  # junk: garbage tensor bytes; torn: garbage header bytes
        checkpoint.save_policy(f"{out}/{name}", make_policy(cfg1), cfg1)
        suffix = "safetensors" if name == "junk" else "json"
        open(f"{out}/{name}.{suffix}", "wb").write(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    checkpoint.save_policy(f"{out}/two", make_policy(cfg2), cfg2)
    header = json.load(open(f"{out}/two.json"))
    header["config"]["layers"] = 1  # the weights of a 2-layer encoder under a 1-layer config
    json.dump(header, open(f"{out}/two.json", "w"))

    start()
    sim.stack("CRE A1 EC35 0 0 90 1000 100", "CRE B1 B744 1 0 90 FL200 250")
    step()
    replies = {}
    for line in ("MARLSA FROBNICATE", "MARLSA DESIRED", "MARLSA DESIRED A1", "MARLSA DESIRED A1 fast",
                 "MARLSA DESIRED A1 -5", "MARLSA DESIRED ZZ999 100", "MARLSA DESIRED A1 100 200",
                 "MARLSA METRICS", "MARLSA LOG", "MARLSA POLICY", "MARLSA RANGE", "MARLSA RANGE far",
                 "MARLSA RANGE -3", "MARLSA REMOVE MAYBE", "MARLSA HELP NOPE", f"MARLSA POLICY {out}/missing",
                 f"MARLSA POLICY {out}/junk", f"MARLSA POLICY {out}/torn", f"MARLSA POLICY {out}/two",
                 f"MARLSA LOG {out}/good.json/x.csv",
                 "MARLSA DESIRED A1,90", f"MARLSA POLICY {out}/good", "MARLSA ON", "MARLSA STATUS"):
        t0 = BS.sim.simt
        replies[line] = command(line)
        step(3)
        replies[line + " @"] = [BS.sim.simt - t0, len(BS.traf.id)]
    emit(replies=replies, desired_a1=HOST.tracker.desired("A1") / KT, policy=HOST.advisor.name)
    step(60)
    emit(after=sim.take_messages(), ticks=HOST.ticks, warnings=sorted(HOST.warnings), ntraf=len(BS.traf.id))


def stop_in_los():
    start()
    command("MARLSA ON")
    HOST.advisor = Fixed(DECREASE)
    replies = dict(on=command("MARLSA STOPLOS ON"), bad=command("MARLSA STOPLOS MAYBE"),
                   bad_seed=command("MARLSA SAMPLE ON x"), sample_on=command("MARLSA SAMPLE ON 7"),
                   sample_off=command("MARLSA SAMPLE OFF"))
    # Head-on, 5.5 NM apart, both slowing to a hover: they stop in LoS, short of NMAC. Then the same pair with the
    # rule off: they hover on.
    sim.stack("CRE S1 EC35 0 0 90 1000 100", f"CRE S2 EC35 0 {5.5 / 60} 270 1000 100")
    gone, _ = fly_noting_removals(120, {"S1", "S2"})
    replies["off"] = command("MARLSA STOPLOS OFF")
    sim.stack("CRE H1 EC35 1 0 90 1000 100", f"CRE H2 EC35 1 {5.5 / 60} 270 1000 100")
    step(120)
    command(f"MARLSA METRICS {ARGS['out']}/stop.csv")
    emit(replies=replies, gone=gone, left=sorted(BS.traf.id), cas={cs: float(BS.traf.cas[k]) for k, cs in
         enumerate(BS.traf.id)}, messages=sim.take_messages())


if __name__ == "__main__":
    run_sections(dict(loading=loading, advise=advise, removals=removals, metrics=metrics, quirks=quirks,
                      bad_input=bad_input, stop_in_los=stop_in_los))
