"""tests/test_scenarios_bluesky.py's BlueSky side: a stock BlueSky (no marl_sa, no plugin) that loads each .scn of
the jobs in ``sys.argv[1]`` (JSON) with ``IC``, steps at ``DT 1`` and prints what it saw as one ``RESULT`` JSON
line. Run by path, as a script of its own: it imports nothing from this repository."""

from __future__ import annotations

import json
import sys
import time


def main(args):
    t_init = time.perf_counter()
    import bluesky as bs

    bs.init(mode="sim", detached=True, workdir=args["workdir"])
    init_s = time.perf_counter() - t_init
    echoes = []  # detached, replies go to bs.net.send, a no-op: keep them to see every command was accepted

    def send(topic, data=None, *a, **k):
        if topic == "ECHO":
            echoes.append(str(data.get("text", "")))

    bs.net.send = send
    KT, FT = 1852.0 / 3600.0, 0.3048
    results = []
    for job in args["jobs"]:
        t_wall = time.perf_counter()
        echoes.clear()
        bs.stack.stack("IC " + job["path"])
        bs.sim.step()  # runs IC, which resets the simulation (and its DT) and queues the file's commands
        bs.stack.stack("DT 1")
        seen, steps = {}, 0
        while bs.sim.simt < job["max_sim_s"]:
            bs.sim.step()
            steps += 1
            t = bs.sim.simt
            for i, acid in enumerate(bs.traf.id):
                route = bs.traf.ap.route[i]
                rec = seen.get(acid)
                if rec is None:
                    rec = seen[acid] = dict(appear_s=t, lnav_at_spawn=bool(bs.traf.swlnav[i]), nwp=route.nwp,
                                            track=[], cas_kt=[], alt_ft=[], wp_switch=[], iactwp=route.iactwp)
                pos = [float(bs.traf.lat[i]), float(bs.traf.lon[i])]
                if route.iactwp != rec["iactwp"]:
                    rec["iactwp"] = route.iactwp
                    rec["wp_switch"].append([t, route.iactwp, *pos])
                if "finish_s" not in rec:
                    if round(t) % job["sample_s"] == 0:
                        rec["track"].append([t, *pos])
                        rec["cas_kt"].append(float(bs.traf.cas[i]) / KT)
                        rec["alt_ft"].append(float(bs.traf.alt[i]) / FT)
                    if not bs.traf.swlnav[i] and route.iactwp == route.nwp - 1:
                        rec["finish_s"], rec["finish_pos"] = t, pos
                elif t >= rec["finish_s"] + job["after_finish_s"] and "after_pos" not in rec:
                    rec["after_pos"] = pos
                    bs.stack.stack("DEL " + acid)
            if bs.traf.ntraf == 0 and not bs.stack.get_scendata()[0]:
                break
        results.append(dict(path=job["path"], aircraft=seen, end_sim_s=bs.sim.simt, steps=steps, echoes=list(echoes),
                            wall_s=time.perf_counter() - t_wall))
    print("RESULT " + json.dumps(dict(init_s=init_s, results=results)))


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
