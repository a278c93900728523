"""Supervision of a graph in threads or processes mode.

Start-up handshake: every node reports "ready" (setup done, inbox bound, links
connected) before any source gets "start", so no frame is lost to a slow joiner.
Heartbeats every 0.2 s carry each node's stats. A node that dies (process exit, kill -9,
an exception) is reported and restarted with exponential back-off under a new epoch; its
consumers count the frames it lost. A node that fails during set-up, or crashes more than
max_restarts times, stops the run with its error. SIGINT / SIGTERM stop every node in
order (teardown runs), then stragglers are terminated, and the private temp dir holding
the ipc sockets is removed.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field

import zmq

from . import control as C
from . import forked
from .errors import NodeFailed
from .graphs import Graph
from .host import failed_to_start
from .options import RunOptions
from .paths import REPO
from .runtime import NodeRunner, Plan
from .stats import RunResult, format_table, merge
from .transport import curve_security

log = logging.getLogger("planted")

WORKER = "from planted.stream.runtime import worker_main; worker_main()"
STARTUP_S = 60.0        # set-up may load models
STOP_GRACE_S = 3.0
HURRY_GRACE_S = 0.5     # after a second Ctrl-C
ACK_EVERY_S = 0.1       # fast flow: how often producers hear what the sinks hold
STALL_S = 60.0          # fast flow: no frame moved anywhere for this long = a deadlock, not a slow node


@contextlib.contextmanager
def stop_signals(event: threading.Event, hurry: threading.Event | None = None):
    """SIGINT / SIGTERM set `event`. A second SIGINT sets `hurry` when given (the supervisor:
    its nodes are stopped at once, and its clean-up still runs), else raises KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        if event.is_set() and signum == signal.SIGINT:
            if hurry is None:
                raise KeyboardInterrupt
            if not hurry.is_set():
                log.info("SIGINT again: stopping now")
            hurry.set()
            return
        log.info("%s: stopping", signal.Signals(signum).name)
        event.set()

    prev = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in prev.items():
            signal.signal(s, h)


def reap_stale(dirs=None) -> list[str]:
    """Remove the ipc folders (planted-PID-*) of runs whose supervisor is gone (killed with
    -9: nothing of it could clean up). Only our own folders, only when PID is not running;
    returns what was removed."""
    gone = []
    for base in dirs or {tempfile.gettempdir(), "/tmp"}:
        try:
            entries = list(os.scandir(base))
        except OSError:
            continue
        for e in entries:
            m = STALE.fullmatch(e.name)
            if not m or int(m.group(1)) == os.getpid():
                continue
            try:
                if e.stat(follow_symlinks=False).st_uid != os.getuid() or not e.is_dir(follow_symlinks=False):
                    continue
                os.kill(int(m.group(1)), 0)
            except ProcessLookupError:
                shutil.rmtree(e.path, ignore_errors=True)
                gone.append(e.path)
                log.info("removed the ipc folder %s of a run that was killed", e.path)
            except (OSError, PermissionError):
                continue                # alive (another user's, EPERM), or vanished meanwhile
    return gone


STALE = re.compile(r"planted-(\d+)-[A-Za-z0-9_]+")


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Worker:
    name: str
    epoch: int = 0
    state: str = "starting"     # starting ready running done | waiting (restart) finished
    proc: subprocess.Popen | None = None
    thread: threading.Thread | None = None
    pid: int | None = None
    last_hb: float = 0.0
    stats: dict | None = None   # this incarnation's latest
    merged: dict | None = None  # earlier incarnations
    restarts: int = 0
    restart_at: float = 0.0
    error: dict | None = None
    bye: bool = False
    skip: dict = field(default_factory=dict)    # topic -> frame indices it raised on twice (skipped)
    raised_on: set = field(default_factory=set)  # (topic, frame index) it raised on

    def alive(self) -> bool:
        if self.proc is not None:
            return self.proc.poll() is None
        return self.thread is not None and self.thread.is_alive()


class Supervisor:
    def __init__(self, graph: Graph, mode: str, run: RunOptions,
                 stop: threading.Event | None = None, on_stats=None):
        assert mode in ("threads", "processes"), mode
        self.graph, self.mode, self.run_opts, self.fast = graph, mode, run, run.fast
        self.rt = graph.runtime
        self.stop = stop or threading.Event()
        self.on_stats = on_stats or (lambda table: print(table, file=sys.stderr, flush=True))
        self.workers = {n: Worker(n) for n in graph.nodes}
        self.events: list[str] = []
        self.started = False
        self.key = os.urandom(8).hex()         # the run's envelope key (transport.py)
        self.hurry = threading.Event()         # a second Ctrl-C: stop the nodes without the grace period
        # fast flow acknowledgements: what every sink downstream of a producer holds
        self.below = {n: self._reach(n) for n in graph.nodes}       # n -> nodes downstream of it
        self.durable: dict = {n: {} for n in graph.nodes if not graph.consumers(n)}   # sink -> {topic: index}
        self.acked = {n: -1 for n in graph.nodes}
        self.next_ack = 0.0
        self.ctl_rejects = 0                   # garbage on the control socket

    def _reach(self, name: str) -> set:
        out, todo = set(), list(self.graph.consumers(name))
        while todo:
            c = todo.pop()
            if c not in out:
                out.add(c)
                todo.extend(self.graph.consumers(c))
        return out

    def watermark(self, producer: str) -> int:
        """The highest frame index every sink downstream of `producer` holds (-1: none yet).
        Frame indices are kept along a path (a node's output carries its input's index)."""
        w = None
        for sink, held in self.durable.items():
            if sink not in self.below[producer]:
                continue
            for t in self.graph.nodes[sink].inputs:
                if t == producer or t in self.below[producer]:
                    v = held.get(t, -1)
                    w = v if w is None else min(w, v)
        return -1 if w is None else w

    def send_acks(self, now: float) -> None:
        """Fast flow, at most every ACK_EVERY_S: tell each producer what it may forget."""
        if not self.fast or now < self.next_ack:
            return
        self.next_ack = now + ACK_EVERY_S
        for name, w in self.workers.items():
            if not self.graph.consumers(name) or w.state not in ("running", "done"):
                continue
            mark = self.watermark(name)
            if mark > self.acked[name]:
                self.acked[name] = mark
                self.send(w, C.ACK, upto=mark)

    # addresses ------------------------------------------------------------------------
    def _addresses(self) -> None:
        if self.mode == "threads":
            uid = uuid.uuid4().hex[:12]
            self.addr = {n: f"inproc://planted-{uid}-{n}" for n in self.graph.nodes}
            self.ctl_addr = f"inproc://planted-{uid}-ctl"
            return
        self.ctl_addr = f"ipc://{self.tmp}/ctl"
        if self.rt.transport == "tcp":
            self.addr = {n: f"tcp://{self.rt.host}:{free_port(self.rt.host)}" for n in self.graph.nodes}
        else:
            self.addr = {n: f"ipc://{self.tmp}/{n}" for n in self.graph.nodes}

    def _tmpdir(self) -> str:
        # ipc paths are limited to ~107 bytes; a long TMPDIR falls back to /tmp. The name
        # carries our pid, so the next run can tell a killed run's leftovers (reap_stale).
        prefix = f"planted-{os.getpid()}-"
        d = tempfile.mkdtemp(prefix=prefix)
        if len(d) > 100 - 64:
            os.rmdir(d)
            d = tempfile.mkdtemp(prefix=prefix, dir="/tmp")
        return d

    def plan(self, w: Worker, resume: dict) -> Plan:
        g, rt = self.graph, self.rt
        curve = None
        if rt.curve:
            sec = self.security
            curve = [sec.server_public.decode(), sec.server_secret.decode()]
        return Plan(spec=g.nodes[w.name].to_dict(),
                    inbox=self.addr[w.name] if g.nodes[w.name].inputs else None,
                    consumers=[[c, self.addr[c]] for c in g.consumers(w.name)],
                    ctl=self.ctl_addr, fast=self.fast, hwm=rt.hwm, epoch=w.epoch, run=dataclasses.asdict(self.run_opts),
                    resume=resume, curve=curve, remote=rt.remote, key=self.key,
                    parent_pid=os.getpid() if self.mode == "processes" else 0)

    def launch(self, w: Worker, resume: dict | None = None) -> None:
        plan = self.plan(w, resume or {})
        w.state, w.last_hb, w.error, w.bye, w.stats = "starting", time.monotonic(), None, False, None
        if self.mode == "threads":
            w.thread = threading.Thread(target=NodeRunner(plan, self.ctx).run, daemon=True,
                                        name=f"planted-{w.name}")
            w.thread.start()
            return
        env = dict(os.environ, PLANTED_LOG_LEVEL=str(logging.getLogger("planted").getEffectiveLevel()))
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
        # own session: a terminal's Ctrl-C reaches only the supervisor, which stops nodes in order
        if self.ctx is None and forked.enabled():     # first start: forked, stacks already imported
            w.proc = forked.ForkedNode(json.dumps(dataclasses.asdict(plan)), env)
        else:
            w.proc = subprocess.Popen([sys.executable, "-c", WORKER, json.dumps(dataclasses.asdict(plan))],
                                      env=env, start_new_session=True)
        w.pid = w.proc.pid
        log.debug("node %s: pid %d (epoch %d)", w.name, w.pid, w.epoch)

    # control ---------------------------------------------------------------------------
    def send(self, w: Worker, kind: str, **body) -> None:
        self.router.send_multipart([C.identity(w.name, w.epoch), C.pack(kind, **body)])

    def pump(self, timeout_ms: int) -> None:
        if not self.router.poll(timeout_ms, zmq.POLLIN):
            return
        while True:
            try:
                ident, payload = self.router.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            try:
                name, epoch = C.parse_identity(ident)
                w = self.workers.get(name)
                if w is None:
                    raise ValueError(f"from an unknown peer {ident[:40]!r}")
                if epoch != w.epoch:
                    continue                # a message from an earlier incarnation
                msg = C.unpack_from_node(payload)
            except ValueError as e:         # a stray local peer, garbage: never the end of the run
                self.ctl_rejects += 1
                log.warning("rejected: control socket: %s", e)
                continue
            self.on_message(w, msg)

    def last_words(self, w: Worker, timeout_s: float = 1.0) -> None:
        """A node that just died may still have its error and stats on the way."""
        end = time.monotonic() + timeout_s
        while not w.bye and time.monotonic() < end:
            self.pump(50)

    def on_message(self, w: Worker, msg: dict) -> None:
        t = msg["t"]
        w.last_hb = time.monotonic()
        if "stats" in msg:
            new = msg["stats"]
            if "hops" not in new and w.stats:          # a cheap heartbeat: keep the last percentiles
                new["hops"], new["proc"] = w.stats.get("hops", {}), w.stats.get("proc")
            w.stats = new
            held = self.durable.get(w.name)
            if held is not None:                       # a sink: what it took is in its output
                for topic, i in (new.get("last_in") or {}).items():
                    if type(i) is int and i > held.get(topic, -1):
                        held[topic] = i
        if t == C.HELLO:
            w.pid = msg["pid"]
        elif t == C.READY:
            w.state = "ready"
            if self.started:                  # a restarted node joins the running graph
                self.send(w, C.START)
                w.state = "running"
                for up in self.graph.nodes[w.name].inputs:
                    if self.mode == "threads":
                        self.send(self.workers[up], C.RECONNECT, to=w.name)
                    # fast: what it may not have got (resync marker first); live: the end of
                    # stream if the producer had finished
                    if self.workers[up].state in ("running", "done"):
                        self.send(self.workers[up], C.RESEND, to=w.name)
        elif t == C.DONE:
            w.state = "done"
        elif t == C.ERROR:
            w.error = msg
        elif t == C.BYE:
            w.bye = True

    # the run ------------------------------------------------------------------------
    def run(self) -> RunResult:
        t0 = time.monotonic()
        if self.mode == "processes":
            reap_stale()
        self.tmp = self._tmpdir() if self.mode == "processes" else None
        self.ctx = self.router = None
        interrupted = False
        # the signal handlers cover the clean-up too: a second Ctrl-C hurries it, never skips it
        with stop_signals(self.stop, self.hurry):
            try:
                if self.rt.curve:
                    self.security = curve_security(None if self.rt.curve is True else self.rt.curve,
                                                   self.rt.remote)
                self._addresses()
                log.debug("graph %s: %s mode, %s flow, tmp %s", self.graph.name, self.mode,
                          "fast" if self.fast else "live", self.tmp)
                if self.mode == "processes" and forked.enabled():
                    for w in self.workers.values():    # forked before this process holds a context
                        self.launch(w)
                self.ctx = zmq.Context()
                self.router = self.ctx.socket(zmq.ROUTER)
                self.router.linger = 0
                self.router.bind(self.ctl_addr)        # a node's connect before the bind is retried
                for w in self.workers.values():
                    if w.proc is None and w.thread is None:
                        self.launch(w)
                if self.startup():
                    interrupted = self.loop()
                else:
                    interrupted = True
            finally:
                try:
                    if self.router is not None:
                        clean = self.shutdown()
                        self.router.close(0)
                    else:                              # failed before the control socket: no one to ask
                        clean = self._kill_forked()
                    if clean and self.ctx is not None:
                        self.ctx.term()
                finally:
                    if self.tmp:
                        shutil.rmtree(self.tmp, ignore_errors=True)
        return RunResult(self.snapshot(), self.mode, "fast" if self.fast else "live",
                         time.monotonic() - t0, interrupted, self.events, self.ctl_rejects)

    def startup(self) -> bool:
        """Wait until every node is ready, then start them all. False if interrupted."""
        deadline = time.monotonic() + STARTUP_S
        while not all(w.state == "ready" for w in self.workers.values()):
            if self.stop.is_set():
                return False
            self.pump(50)
            for w in self.workers.values():
                if w.error or not w.alive():
                    self.last_words(w)
                    why = w.error["text"] if w.error else self._exit_reason(w)
                    code = w.error.get("exit_code", 1) if w.error else 1
                    raise failed_to_start(w.name, why, code)
            if time.monotonic() > deadline:
                late = [w.name for w in self.workers.values() if w.state != "ready"]
                raise NodeFailed(f"nodes not ready after {STARTUP_S:.0f} s: {', '.join(late)}")
        for w in self.workers.values():
            self.send(w, C.START)
            w.state = "running"
        self.started = True
        self.started_at = time.monotonic()       # the stream clock's origin, for live restarts
        return True

    def loop(self) -> bool:
        """Until every node is done; True if interrupted."""
        every = self.rt.stats_every_s if not self.fast else 0
        next_stats = time.monotonic() + every
        moved, moved_at = -1, time.monotonic()
        while not all(w.state in ("done", "finished") for w in self.workers.values()):
            if self.stop.is_set():
                return True
            self.pump(50)
            now = time.monotonic()
            for w in self.workers.values():
                self.check(w, now)
            self.send_acks(now)
            total = sum((w.stats or {}).get("in", 0) + (w.stats or {}).get("out", 0) + w.restarts
                        for w in self.workers.values())
            if total != moved:
                moved, moved_at = total, now
            elif self.fast and now - moved_at > STALL_S:
                raise NodeFailed(f"no frame moved for {STALL_S:.0f} s (a bug in the runtime or a node); "
                                 f"not finished: {self._stall_report(now)}")
            if every and now >= next_stats:
                next_stats = now + every
                self.on_stats(format_table(self.snapshot()))
        return False

    def snapshot(self) -> dict:
        return {n: dict(merge(w.merged, w.stats or {}), restarts=w.restarts)
                for n, w in self.workers.items()}

    def _stall_report(self, now: float) -> str:
        """Each unfinished node's state and counts: what a stall's one line must say to be
        diagnosed from a CI log alone."""
        out = []
        for w in self.workers.values():
            if w.state in ("done", "finished"):
                continue
            st = w.stats or {}
            counts = " ".join(f"{k} {st.get(k, 0)}" for k in ("in", "out", "msgs_in", "rejects", "dups", "lost"))
            out.append(f"{w.name} ({w.state}, epoch {w.epoch}, restarts {w.restarts}, {counts}, "
                       f"last_in {st.get('last_in', {})}, heartbeat {now - w.last_hb:.1f} s ago)")
        return "; ".join(out)

    def check(self, w: Worker, now: float) -> None:
        if w.state == "waiting":
            if now >= w.restart_at:
                self.launch(w, self.resume_of(w))
            return
        if w.state == "finished":
            return
        if not w.alive():
            self.last_words(w, 0.3)
            if w.state == "done":
                w.state = "finished"
            elif w.state in ("starting", "ready"):
                why = w.error["text"] if w.error else self._exit_reason(w)
                raise NodeFailed(f"node {w.name!r} failed while restarting: {why}")
            else:
                self.crashed(w, now)
        elif w.state == "running" and now - w.last_hb > self.rt.heartbeat_timeout_s:
            log.error("node %s: no heartbeat for %.1f s, killing it", w.name, now - w.last_hb)
            if w.proc is None:
                raise NodeFailed(f"node {w.name!r} hung (no heartbeat for "
                                 f"{self.rt.heartbeat_timeout_s:.0f} s)")
            w.proc.kill()

    def resume_of(self, w: Worker) -> dict:
        """What a restarted node needs to lose nothing and count exactly (runtime docstring)."""
        last = w.merged or {}
        spec = self.graph.nodes[w.name]
        if not spec.inputs:
            # fast: again from what every sink holds (what it sent after that may have died
            # in its queues; repeats are dropped downstream); live: after what it sent
            out = last.get("last_out", -1)
            if self.fast:
                return {"last_out": min(out, self.watermark(w.name))}
            return {"last_out": out, "present_ns": int((time.monotonic() - self.started_at) * 1e9)}
        resume = {"skip": w.skip} if w.skip else {}
        if self.fast:                             # wait for each live producer's re-send
            resume["resync"] = {t: self.workers[t].epoch for t in spec.inputs
                                if self.workers[t].state in ("running", "done")}
        if not self.graph.consumers(w.name):     # a sink: nobody downstream counts for it
            # a topic it never reported (killed before its heartbeat said so): -1, so the
            # new one still counts the jump as lost (an upper bound) rather than nothing
            last_in = last.get("last_in", {})
            resume["last_in"] = {t: last_in.get(t, -1) for t in spec.inputs}
        return resume

    def crashed(self, w: Worker, now: float) -> None:
        why = w.error["text"] if w.error else self._exit_reason(w)
        if w.error and w.error.get("permanent"):          # would fail the same way again
            raise NodeFailed(why, w.error.get("exit_code", 1))
        at = (w.error or {}).get("at")
        if isinstance(at, list) and len(at) == 2:
            # raised on the same frame twice: the restarts skip it (once could be transient,
            # and the re-send gives it the frame again)
            at = (str(at[0]), at[1])
            if at in w.raised_on:
                w.skip.setdefault(at[0], []).append(at[1])
            w.raised_on.add(at)
        if w.stats:
            keep = {"last_in": w.stats.get("last_in", {}), "last_out": w.stats.get("last_out", -1)}
            w.merged = dict(merge(w.merged, w.stats), **keep)
        w.stats = None
        if w.restarts >= self.rt.max_restarts:
            raise NodeFailed(f"node {w.name!r} crashed {w.restarts + 1} times, giving up (last: {why})")
        delay = min(0.1 * 2 ** w.restarts, 2.0)
        w.restarts += 1
        w.epoch += 1
        w.state, w.restart_at = "waiting", now + delay
        line = (f"node {w.name!r} crashed ({why}); restart {w.restarts} of {self.rt.max_restarts} "
                f"in {delay:.1f} s")
        self.events.append(line)
        log.error("%s", line)

    @staticmethod
    def _exit_reason(w: Worker) -> str:
        if w.proc is None:
            return "thread ended"
        rc = w.proc.returncode
        if rc is not None and rc < 0:
            return f"killed by {signal.Signals(-rc).name}"
        return f"exit status {rc}"

    def _kill_forked(self) -> bool:
        for w in self.workers.values():
            if w.proc is not None and w.proc.poll() is None:
                w.proc.kill()
                w.proc.wait()
        return True

    def shutdown(self) -> bool:
        """Stop every node (teardown runs), then terminate stragglers. True if all ended."""
        deadline = time.monotonic() + STOP_GRACE_S
        hurried = False
        next_send = 0.0
        while any(w.alive() for w in self.workers.values()) and time.monotonic() < deadline:
            if self.hurry.is_set() and not hurried:     # a second Ctrl-C: a short grace only
                hurried, deadline = True, min(deadline, time.monotonic() + HURRY_GRACE_S)
            if time.monotonic() >= next_send:   # again and again: a node still starting up
                next_send = time.monotonic() + 0.1     # may not have been connected the first time
                for w in self.workers.values():
                    if w.alive():
                        self.send(w, C.STOP)
            self.pump(20)
        self.pump(0)
        ok = True
        for w in self.workers.values():
            if w.proc is not None and w.proc.poll() is None:
                log.warning("node %s did not stop in %.0f s, terminating it", w.name, STOP_GRACE_S)
                w.proc.terminate()
                try:
                    w.proc.wait(1.0)
                except subprocess.TimeoutExpired:
                    w.proc.kill()
                    w.proc.wait()
            elif w.thread is not None and w.thread.is_alive():
                log.warning("node %s did not stop in %.0f s (thread left behind)", w.name, STOP_GRACE_S)
                ok = False
        return ok
