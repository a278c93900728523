"""Node processes forked from the supervisor (processes mode), which has imported their
stacks already (checking the graph imports every node class).

Started as `python -c ... worker_main()`, every node process imported numpy, scipy, pyzmq,
onnxruntime and its node's module anew: five or six interpreters importing at once on two
cores took 2-3 s before the first frame (bench/start.py). A forked node starts in
milliseconds. It gets what the subprocess path gave it: its own session (a terminal's
Ctrl-C reaches only the supervisor), the environment it was launched with, logging as a
fresh node process has it (none of the parent's handlers), death with the supervisor
(runtime._die_with_parent), and it never returns into the supervisor's code (os._exit).

Only the first start of each node forks, before the supervisor opens its ZeroMQ context
(a process must not fork while it holds a context: its I/O threads do not survive the
fork). A restarted node starts as a fresh interpreter, as before. `PLANTED_FORK=0` starts
every node as a fresh interpreter.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
import traceback


def enabled() -> bool:
    """Linux only (elsewhere, macOS, fork without exec is unsafe with some system libraries),
    and only while this process runs no other Python thread: one holding a lock at the fork
    (logging, an import, another run's node thread in the same process, as in a test session)
    would leave the child waiting on it forever."""
    return (os.environ.get("PLANTED_FORK", "1") != "0" and sys.platform.startswith("linux")
            and threading.active_count() == 1)


def _reset_logging() -> None:
    for name in (None, "planted"):
        lg = logging.getLogger(name)
        for h in list(lg.handlers):
            lg.removeHandler(h)
    planted = logging.getLogger("planted")
    planted.setLevel(logging.NOTSET)
    planted.propagate = True


class ForkedNode:
    """subprocess.Popen's face (pid, poll, returncode, wait, terminate, kill) on a node
    process forked from this one; return codes as Popen's (-N: killed by signal N)."""

    def __init__(self, plan_json: str, env: dict):
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:                                   # the node process
            try:
                os.setsid()
                os.environ.clear()
                os.environ.update(env)
                _reset_logging()
                from planted.stream.runtime import worker_main
                worker_main(plan_json)                 # ends with os._exit
            except BaseException:
                traceback.print_exc()
            finally:
                os._exit(1)
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:                 # reaped elsewhere: its status is gone
                self.returncode = 255
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(f"node pid {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)
