"""tests/test_kill_train.py's zygote: a process that imports the trainer once, then forks one child a trial.

Protocol, one JSON line each way: it prints ``READY``, then for each request line on stdin forks a child that
trains (``train.main(req["argv"])``, its stdout and stderr into ``req["stdio"]``), optionally with the file-op hook
(``req["hook"]``, ``req["kill"]``: SIGKILL at the n-th counted open, rename or unlink under ``req["root"]``, each
logged to ``req["ops"]``), a worker reported dead at step ``req["worker_dies_at_step"]``, or a SIGKILL after
``req["kill_after_s"]``; once the child and its session are gone it answers ``{"rc": ..., "orphans": [...]}``.
Run as ``python -m tests.bluesky_scripts.train_zygote`` from the repository root.
"""

from __future__ import annotations

import builtins
import io
import json
import os
import signal
import sys
import time
import traceback

# What train() imports on its way: imported here once, for every child.
import torch._dynamo  # noqa: F401
import torch.utils.tensorboard  # noqa: F401
import tqdm  # noqa: F401

from marl_sa.envs import fastsim  # noqa: F401
from marl_sa.envs.types import WorkerError
from marl_sa.rl import train

OPS = {"open": (io, "open"), "os.open": (os, "open"), "replace": (os, "replace"), "rename": (os, "rename"),
       "unlink": (os, "unlink")}


def install_hook(root, kill, log_fd):
    """Count the opens, renames and unlinks of paths under root (log each); SIGKILL at kill["n"]."""
    count = 0
    for name, (module, attr) in OPS.items():
        real = getattr(module, attr)

        def hooked(*args, _real=real, _name=name, **kwargs):
            nonlocal count
            paths = [os.fspath(a) for a in args[:2] if isinstance(a, (str, os.PathLike))]
            if _name != "replace" and _name != "rename":
                paths = paths[:1]
            mode = args[1] if _name == "open" and len(args) > 1 else kwargs.get("mode", "")
            if not any(p.startswith(root) for p in paths) or not matches(kill, _name, paths, mode):
                return _real(*args, **kwargs)
            count += 1
            os.write(log_fd, (json.dumps([count, _name, [os.path.relpath(p, root) for p in paths],
                                          str(mode)]) + "\n").encode())
            if kill.get("n") == count and kill.get("when") == "before":
                os.kill(os.getpid(), signal.SIGKILL)
            try:
                return _real(*args, **kwargs)
            finally:  # an op that failed (an open of a file not there) is passed too
                if kill.get("n") == count and kill.get("when") == "after":
                    os.kill(os.getpid(), signal.SIGKILL)

        setattr(module, attr, hooked)
        if name == "open":
            builtins.open = hooked


def matches(kill, name, paths, mode):
    """Whether an op counts for kill: all ops, or those of kill["op"] on a path ending kill["path"]."""
    if "op" in kill and kill["op"] != name:
        return False
    if "path" in kill and not any(p.endswith(kill["path"]) for p in paths):
        return False
    return "mode" not in kill or kill["mode"] == mode


class FailingWorker:
    """A vector env whose worker is reported dead at its n-th step, as VectorEnv reports it."""

    def __init__(self, vec, at_step):
        self.vec, self.at_step, self.steps = vec, at_step, 0

    def reset(self):
        return self.vec.reset()

    def step(self, actions):
        self.steps += 1
        if self.steps == self.at_step:
            raise WorkerError("environment worker 0 (pid 4242) was killed by SIGKILL; its episode is lost")
        return self.vec.step(actions)

    def close(self):
        self.vec.close()


def child(req):
    os.setsid()  # its session: whatever it starts can be found by session id after its death
    fd = os.open(req["stdio"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    if req.get("hook"):
        install_hook(req["root"], req.get("kill", {}), os.open(req["ops"], os.O_WRONLY | os.O_CREAT | os.O_APPEND))
    if req.get("worker_dies_at_step"):
        make = train.make_vector_env
        train.make_vector_env = lambda args, seed: FailingWorker(make(args, seed), req["worker_dies_at_step"])
    try:
        rc = train.main(req["argv"])
    except SystemExit as exc:
        rc = exc.code
        if not isinstance(rc, int) and rc is not None:
            print(rc, file=sys.stderr)
            rc = 1
    except BaseException:
        traceback.print_exc()
        rc = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc or 0)


def session_members(sid):
    members = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                members.append(int(entry))
    return members


def serve():
    train.memory_needed_bytes(train.Args(backend="fast"))  # its first model (on the meta device) imports more
    print("READY", flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            child(req)
        if req.get("kill_after_s") is not None:
            time.sleep(req["kill_after_s"])
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        _, status = os.waitpid(pid, 0)
        deadline = time.monotonic() + 20.0
        while session_members(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        print(json.dumps({"rc": os.waitstatus_to_exitcode(status), "orphans": session_members(pid)}), flush=True)


if __name__ == "__main__":  # a BlueSky run's workers (spawned) import this file again as their main module
    serve()
