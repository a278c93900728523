"""The worker side of threads and processes mode: one node's loop (`NodeRunner`).

planted.stream.runner.run_graph is the entry point; planted.stream.supervisor starts one
NodeRunner per node (a thread, or a process through `worker_main`). A runner owns its
node's sockets: its inbox (one PULL socket), one PUSH link per consumer of its topic, and a
control link (DEALER) to the supervisor (planted.stream.control: start-up handshake,
heartbeats, stats and stop). It never imports the supervisor.

Flow (docs/runtime.md):
  fast  lossless: blocking sends (back-pressure at the links' high-water mark), every
        frame exactly once and in order, end of stream propagated, then flush().
  live  latest wins: sends never block (a full link is a counted drop) and a consumer
        drains its inbox and processes only the newest frame per topic (the rest are
        counted drops), so latency and memory stay bounded.
A crash in fast flow loses nothing: every producer keeps what it sent (`sent`, bounded by
RESEND_MAX_BYTES) until the supervisor acknowledges that every sink downstream has those
frames (ACK, from the sinks' heartbeats), and re-sends the rest to a restarted consumer
(RESEND), in order, under the same message sequence numbers, so a copy that got through
anyway is dropped by number. The restarted node re-computes its outputs from there; what
downstream already had arrives again under the node's new epoch and is dropped by frame
index (`dups`). A restarted file sink also skips what its file already holds
(node.last_written()). Only what fell out of a full resend buffer can be lost, and a
consumer counts that as a jump in the frame indices (`lost`, per producer topic).
Live flow re-sends nothing: the loss is the frames in flight, counted the same way.
"""
from __future__ import annotations

import ctypes
import gc
import json
import logging
import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import zmq

from . import control as C
from .errors import BadMessage, PlantedError
from .graphs import NodeSpec
from .host import build_node, deliver
from .messages import MAX_MESSAGE_BYTES, Frame, decode, encode
from .options import RunOptions
from .stats import NodeStats
from .transport import (BATCH, FRAME, MAX_BATCH, RESYNC, Inlet, Outlet, Security, Stopped,
                        batch_parts, envelope, eos_parts, parse, parse_envelope, readable, recv_parts,
                        split_batch, writable)

NOBLOCK = int(zmq.NOBLOCK)
SLOW_YIELD_NS = 200_000      # fast flow: a source slower than this per frame does not batch
BATCH_WINDOW_NS = 2_000_000  # fast flow: the longest a frame waits for its batch (unless a
                             # source or process() itself takes longer before the next check)

log = logging.getLogger("planted")

HEARTBEAT_S = 0.2
RESEND_MAX_BYTES = 64 * 1024 * 1024     # fast flow: sent, not yet acknowledged (per producer)
TICK_S = 0.02           # how often a busy node looks at its control link
LATENCY_EVERY = 10      # heartbeats between two latency summaries (2 s)


@dataclass
class Plan:
    """Everything one NodeRunner needs; plain data, JSON-able for a worker process."""
    spec: dict                         # NodeSpec.to_dict()
    inbox: str | None                  # address to bind, None for a source
    consumers: list                    # [[consumer name, address], ...]
    ctl: str                           # supervisor's control address
    fast: bool
    hwm: int
    epoch: int = 0                     # restart count of this node
    run: dict = field(default_factory=dict)       # RunOptions, as a dict
    # after a restart (Supervisor.resume_of): last_in {topic: index} (a sink), last_out (a
    # source: starts after it), resync {topic: producer epoch} (fast: wait for its re-send),
    # skip {topic: [index]} (frames it raised on twice), present_ns (a live source's clock)
    resume: dict = field(default_factory=dict)
    curve: list | None = None          # [server public, server secret] z85 str
    remote: bool = False
    parent_pid: int = 0
    key: str = ""                      # hex: the run's envelope key (transport.py)

    def security(self) -> Security:
        if self.curve:
            return Security(self.remote, self.curve[0].encode(), self.curve[1].encode())
        return Security(self.remote)


class _Track:
    """Per input topic: the producer's epoch, the last frame index seen, and the last
    message sequence number of that producer incarnation (seq_epoch)."""
    __slots__ = ("epoch", "last", "restarted", "eos", "seq", "seq_epoch", "resync", "dup_epoch")

    def __init__(self, last: int = -1, epoch: int | None = 0, resync: int | None = None):
        self.epoch, self.last, self.restarted, self.eos = epoch, last, epoch is None, False
        self.seq, self.seq_epoch = -1, None
        self.resync = resync      # restarted, fast flow: the producer epoch whose re-send we wait for
        self.dup_epoch = None     # the producer epoch whose duplicates arrived last


class NodeRunner:
    """One node's loop in a thread or a process; owns the node's sockets."""

    def __init__(self, plan: Plan, ctx: zmq.Context):
        self.plan, self.ctx = plan, ctx
        self.spec = NodeSpec(**plan.spec)
        self.name = self.spec.name
        self.stats = NodeStats(self.name)
        self.node = None
        self.inlet: Inlet | None = None
        self.outlets: list[Outlet] = []
        self.ctl: zmq.Socket | None = None
        self.next_tick = self.next_hb = 0.0
        self.n_hb = 0
        last_in = plan.resume.get("last_in", {})
        resync = plan.resume.get("resync", {})
        self.track = {t: (_Track(last_in[t], None, resync.get(t)) if t in last_in else _Track(resync=resync.get(t)))
                      for t in self.spec.inputs}
        self.eos_last = -1
        self.received: set = set()       # control kinds received and not yet waited for
        self.key = bytes.fromhex(plan.key)
        self.seq = 0                     # number of the last message this incarnation sent
        self.sent: deque = deque()       # fast flow: (last frame index, seq, parts, bytes) not yet acknowledged
        self.sent_bytes = 0
        self.resending = False
        self.resend_again: list = []     # outlets asked for a re-send while one was under way
        self.eos_sent = False
        self.in_hand: tuple | None = None            # (topic, frame index) inside process() now
        self.skip = {t: set(v) for t, v in plan.resume.get("skip", {}).items()}
        self.pending: list = []          # fast flow: encoded frames (parts) not sent yet
        self.pending_idx: list = []      # their frame indices
        self.pending_bytes = 0
        self.pending_since = 0           # monotonic ns when the first of them was queued

    # control link ----------------------------------------------------------------
    def send_ctl(self, kind: str, **body) -> None:
        self.ctl.send(C.pack(kind, epoch=self.plan.epoch, **body), zmq.NOBLOCK)

    def summary(self, latencies: bool = True) -> dict:
        return self.stats.summary(getattr(self.node, "counters", None), latencies)

    def tick(self, force: bool = False) -> None:
        """Heartbeat and control, at most every TICK_S; raises Stopped on "stop"."""
        now = time.monotonic()
        if now < self.next_tick and not force:
            return
        self.next_tick = now + TICK_S
        if now >= self.next_hb:
            self.next_hb = now + HEARTBEAT_S
            self.n_hb += 1
            # percentiles cost ~1 ms: only every LATENCY_EVERY-th heartbeat, so they do not
            # show up as a tail in the very latencies they measure
            self.send_ctl(C.HB, stats=self.summary(self.n_hb % LATENCY_EVERY == 0))
            if self.plan.parent_pid and os.getppid() != self.plan.parent_pid:
                raise Stopped("supervisor gone")
        while self.ctl.poll(0, zmq.POLLIN):
            self.control(C.unpack(self.ctl.recv()))

    def control(self, msg: dict) -> str:
        t = msg["t"]
        self.received.add(t)
        if t == C.STOP:
            raise Stopped("stop")
        if t == C.ACK:
            self.acknowledged(msg["upto"])
        if t in (C.RECONNECT, C.RESEND):
            for o in self.outlets:
                if o.consumer != msg["to"]:
                    continue
                if t == C.RECONNECT:             # threads mode: inproc links do not reconnect
                    o.reconnect()
                else:
                    self.resend(o)
        return t

    def env(self, kind: bytes) -> bytes:
        """The envelope of the next message (its sequence number taken)."""
        self.seq += 1
        return envelope(kind, self.plan.epoch, self.name, self.key, self.seq)

    def acknowledged(self, w: int) -> None:
        """Every sink downstream holds the frames up to index w: forget them."""
        while self.sent and self.sent[0][0] <= w:
            self.sent_bytes -= self.sent.popleft()[3]

    def resend(self, o: Outlet) -> None:
        """A restarted consumer. Fast flow: a resync marker, then everything not yet
        acknowledged, in order, under the same sequence numbers (the consumer drops what it
        got before the marker, and copies by number); then the end of stream if it was sent.
        Live flow: only the end of stream."""
        if self.resending:
            # asked again while a blocking send of a re-send waits: the consumer restarted
            # again mid-way and waits for a new resync marker, so start over once this ends
            self.resend_again.append(o)
            return
        self.resending = True
        try:
            todo = [o]
            while todo:
                o = todo.pop(0)
                self._resend_to(o)
                todo += [x for x in self.resend_again if x not in todo]
                self.resend_again.clear()
        finally:
            self.resending = False

    def _resend_to(self, o: Outlet) -> None:
        if self.plan.fast:
            first = self.sent[0][1] if self.sent else self.eos_seq if self.eos_sent else self.seq + 1
            o.send([envelope(RESYNC, self.plan.epoch, self.name, self.key, first)], True, self.tick)
            n = sum(len(p[1]) if p[0][:1] == BATCH else 1 for _, _, p, _ in self.sent)
            log.info("[%s] re-sending %d frame(s) to the restarted %s", self.name, n, o.consumer)
            for _, _, parts, _ in list(self.sent):
                o.send(parts, True, self.tick)
        if self.eos_sent:
            o.send(self.eos_parts, True, self.tick)

    def keep_sent(self, last: int, parts: list) -> None:
        """Fast flow: keep a message until it is acknowledged (bounded: beyond
        RESEND_MAX_BYTES the oldest go, and a restart could lose those, counted downstream).
        Kept before it is sent: a resend while a link blocks on it includes it (the copy
        sent after is dropped by number), so no consumer can miss it."""
        n = sum(map(len, parts))
        self.sent.append((last, self.seq, parts, n))
        self.sent_bytes += n
        while self.sent_bytes > RESEND_MAX_BYTES and len(self.sent) > 1:
            self.sent_bytes -= self.sent.popleft()[3]
            self.stats.resend_evicted += 1

    def wait_for(self, kind: str) -> None:
        """Until the supervisor sends `kind`. Its heartbeat tick reads the control link too:
        what it took is in `received` (a START taken there was lost, and the node waited
        forever while its heartbeats said it was running: the CI stall)."""
        while kind not in self.received:
            if self.ctl.poll(int(HEARTBEAT_S * 1000), zmq.POLLIN):
                self.control(C.unpack(self.ctl.recv()))
            self.tick(force=True)
        self.received.discard(kind)

    # the run -----------------------------------------------------------------------
    def run(self) -> int:
        """0 after a clean stop, 1 after an error (reported on the control link)."""
        p = self.plan
        self.ctl = self.ctx.socket(zmq.DEALER)
        self.ctl.linger = 500       # its last words (error, bye) must reach the supervisor
        self.ctl.identity = C.identity(self.name, p.epoch)
        self.ctl.connect(p.ctl)
        self.stats.start_cpu()
        stage = "setup"
        try:
            self.send_ctl(C.HELLO, pid=os.getpid())
            self.node = build_node(self.spec, RunOptions(**p.run), p.epoch)
            self.node.setup()
            self.skip_written()
            gc.collect()
            gc.freeze()      # what set-up loaded (modules, models) is never scanned again: fewer GC pauses
            sec = p.security()
            if p.inbox:
                self.inlet = Inlet(self.ctx, p.inbox, p.hwm, sec)
            self.outlets = [Outlet(self.ctx, c, a, p.hwm, sec) for c, a in p.consumers]
            self.send_ctl(C.READY)
            self.wait_for(C.START)
            stage = "run"
            if self.inlet is None:
                self.run_source()
            else:
                self.run_inputs()
            self.send_ctl(C.DONE, stats=self.summary())
            self.wait_for(C.STOP)
            return 0
        except Stopped:
            return 0
        except Exception as e:   # a node bug or a fatal input: report it, the supervisor decides
            # a PlantedError (missing folder, wrong version, no such topic, bad option) is
            # permanent: a restart would fail the same way, so the supervisor ends the run
            # with its one line; anything else may be transient (a bug on one frame, a kill)
            permanent = isinstance(e, PlantedError) and not isinstance(e, BadMessage)
            if not permanent:
                log.error("[%s] %s failed: %s: %s", self.name, stage, type(e).__name__, e,
                          exc_info=log.isEnabledFor(logging.DEBUG))
            at = {} if self.in_hand is None else {"at": list(self.in_hand)}     # the frame it crashed on
            self.send_ctl(C.ERROR, stage=stage, text=str(e) if permanent else f"{type(e).__name__}: {e}",
                          exit_code=getattr(e, "exit_code", 1), permanent=permanent, **at)
            return 1
        finally:
            try:
                if self.node is not None:
                    self.node.teardown()
            finally:
                self.send_ctl(C.BYE, stats=self.summary())
                for s in [*self.outlets, *([self.inlet] if self.inlet else [])]:
                    s.close()
                self.ctl.close()        # lingers: the last words get out

    def skip_written(self) -> None:
        """A restarted file sink: what its output already holds (it may be more than its
        last heartbeat said) is not taken again when upstream re-sends it."""
        lw = getattr(self.node, "last_written", None)
        n = lw() if self.plan.epoch > 0 and lw is not None and len(self.track) == 1 else None
        if n is not None:                 # the file, not the last heartbeat, says what it holds
            tr = next(iter(self.track.values()))
            tr.last, tr.epoch, tr.restarted = n, None, True

    def emit(self, frames: list) -> None:
        """Stamp and send. Fast flow: frames queue in `pending` and leave together
        (send_pending) at the end of an inbox round, or when the batch is full."""
        fast = self.plan.fast
        for f in frames:
            if not isinstance(f, Frame):
                raise TypeError(f"process() returned {type(f).__name__}, not a Frame")
            f.stamp(self.name)
            try:
                parts = encode(f, copy=fast)    # fast: a node may reuse its arrays before the batch leaves
            except BadMessage as e:             # over the message limit: the link would drop it unseen
                self.reject(e)
                continue
            if not fast:
                parts = [self.env(FRAME), *parts]
                for o in self.outlets:
                    if not o.send(parts, False):
                        self.stats.drops += 1
                        self.stats.dropped_to[o.consumer] = self.stats.dropped_to.get(o.consumer, 0) + 1
                self.stats.emitted(f.frame)
                continue
            n = sum(map(len, parts))
            if self.pending and self.pending_bytes + n > MAX_MESSAGE_BYTES:
                self.send_pending()
            now = time.monotonic_ns()
            if not self.pending:
                self.pending_since = now
            self.pending.append(parts)
            self.pending_idx.append(f.frame)
            self.pending_bytes += n
            # full, or the first has waited long enough (a slow process(): downstream
            # keeps working in parallel instead of waiting for the whole round)
            if len(self.pending) >= MAX_BATCH or now - self.pending_since >= BATCH_WINDOW_NS:
                self.send_pending()

    def send_pending(self) -> None:
        """Fast flow: what emit() queued, as one message per link (blocking: back-pressure)."""
        if not self.pending:
            return
        parts = batch_parts(self.env(FRAME), self.pending)
        if self.outlets:
            self.keep_sent(self.pending_idx[-1], parts)
        for o in self.outlets:
            o.send(parts, True, self.tick)
        self.stats.emitted(self.pending_idx[-1], len(self.pending_idx))
        self.pending, self.pending_idx, self.pending_bytes = [], [], 0

    def run_source(self) -> None:
        """Fast flow: frames leave in batches while the source yields them quickly (a replay:
        up to MAX_BATCH frames or BATCH_WINDOW_NS since the first one waiting) or while a
        link is full anyway; a source slower than SLOW_YIELD_NS a frame sends each at once."""
        skip = self.plan.resume.get("last_out", -1)
        fast, outlets = self.plan.fast, self.outlets
        # live, restarted: the source resumes at the present (file sources skip the frames
        # that would have played while it was down), not at its last frame
        self.node.start_at_ns = 0 if fast else int(self.plan.resume.get("present_ns", 0))
        t_prev = time.monotonic_ns()
        yield_ns = SLOW_YIELD_NS                  # moving average of the time a frame takes
        for f in self.node.frames():
            now = time.monotonic_ns()
            yield_ns += (now - t_prev - yield_ns) >> 3
            self.tick()
            if skip >= 0 and f.frame <= skip:     # a restarted replay resumes after what it sent
                t_prev = time.monotonic_ns()
                continue
            self.emit([f])
            if fast and self.pending and (yield_ns >= SLOW_YIELD_NS or now - self.pending_since >= BATCH_WINDOW_NS) \
                    and all(writable(o.sock) for o in outlets):
                self.send_pending()
            t_prev = time.monotonic_ns()
        self.finish()

    def finish(self) -> None:
        self.send_pending()
        self.eos_last = max(self.stats.last_out, self.eos_last)
        self.seq += 1
        self.eos_seq = self.seq
        self.eos_parts = eos_parts(self.plan.epoch, self.name, self.eos_last, self.key, self.seq)
        for o in self.outlets:
            o.send(self.eos_parts, True, self.tick)
        self.eos_sent = True

    def run_inputs(self) -> None:
        live = not self.plan.fast
        sock = self.inlet.sock
        track = list(self.track.values())
        while not all(t.eos for t in track):
            self.tick()
            try:
                parts = recv_parts(sock)          # waits up to WAIT_MS
            except zmq.Again:
                continue
            if live:
                for p in self.drain(parts):
                    self.handle(p)
                continue
            # fast: everything already waiting (up to a batch of frames) in one round; its
            # outputs leave as one message (sooner if it fills up or takes long: emit)
            n = self.handle(parts)
            while n < MAX_BATCH and readable(sock):
                try:
                    parts = recv_parts(sock, NOBLOCK)
                except zmq.Again:
                    break
                n += self.handle(parts)
            self.send_pending()
        if self.node is not None:
            self.emit(self.node.flush() or [])
        self.finish()

    def drain(self, first: list) -> list:
        """Live: everything waiting now, newest frame per topic kept, the rest counted as drops."""
        batch = [first]
        sock = self.inlet.sock
        while len(batch) < 100_000 and readable(sock):
            try:
                batch.append(recv_parts(sock, NOBLOCK))
            except zmq.Again:
                break
        if len(batch) == 1:
            return batch
        newest, keep = {}, []
        for i, parts in enumerate(batch):
            try:
                env = parse_envelope(parts, self.name, self.key)
            except BadMessage:
                keep.append(i)           # handle() counts and logs it
                continue
            if env.kind != FRAME:        # end of stream (or a batch: never sent in live flow)
                keep.append(i)
            else:
                if env.topic in newest:
                    self.stats.drops += 1
                newest[env.topic] = i
        keep.extend(newest.values())
        return [batch[i] for i in sorted(keep)]

    def reject(self, e: BadMessage) -> None:
        self.stats.rejects += 1
        log.warning("[%s] rejected: %s", self.name, e)

    def handle(self, parts: list) -> int:
        """One message from the inbox; returns the number of frames it held."""
        self.stats.msgs_in += 1
        try:
            msg = parse_envelope(parts, self.name, self.key)
            if msg.kind == BATCH:
                where = f"{self.name} <- {msg.topic}"
                frames = split_batch(parts, where)
            else:
                parse(parts, self.name, msg)
            if msg.topic not in self.track:
                raise BadMessage(f"{self.name} <- {msg.topic}", "not an input topic of this node")
        except BadMessage as e:
            self.reject(e)
            return 1
        tr = self.track[msg.topic]
        n = len(frames) if msg.kind == BATCH else 1
        if msg.kind == RESYNC:            # the re-send to this restarted node starts here
            if tr.resync is not None and msg.epoch == tr.resync:
                tr.resync = None
                tr.seq_epoch, tr.seq = msg.epoch, msg.seq - 1
            return 0
        if tr.resync is not None:
            if msg.epoch == tr.resync:    # queued before the crash, and re-sent after the marker
                self.stats.dups += n
                return n
            tr.resync = None              # the producer restarted too: it starts afresh
        if msg.epoch != tr.seq_epoch:     # a producer incarnation numbers its messages from 1
            tr.seq_epoch, tr.seq = msg.epoch, -1
        if msg.seq:                       # 0: not numbered (a hand-made message, a test)
            if msg.seq <= tr.seq:         # a re-sent message that had got through already
                self.stats.dups += n
                return n
            tr.seq = msg.seq
        if msg.kind == FRAME:
            self.handle_frame(msg.topic, tr, msg.epoch, msg.frame)
            return 1
        if msg.kind == BATCH:
            for fp in frames:
                # heartbeats between the frames of a batch: up to MAX_BATCH slow process() calls
                # (a lossless video sink rendering on a loaded box) outlast the heartbeat timeout
                self.tick()
                try:
                    f = decode(fp, where)
                except BadMessage as e:
                    self.reject(e)
                    continue
                self.handle_frame(msg.topic, tr, msg.epoch, f)
            return len(frames)
        if msg.epoch != tr.epoch:         # end of stream
            tr.restarted = True
        if not tr.eos:
            tr.eos = True
            if tr.restarted and msg.last > tr.last:
                self.count_lost(msg.topic, msg.last - tr.last)
            self.eos_last = max(self.eos_last, msg.last)
        return 1

    def handle_frame(self, topic: str, tr: "_Track", epoch: int, f: Frame) -> None:
        if tr.epoch != epoch:             # the producer (or this node) restarted
            tr.restarted = True
            if f.frame <= tr.last:
                self.stats.dups += 1
                tr.dup_epoch = epoch
                return
            # a gap counts as lost only at the first frame of the new incarnation; after its
            # re-computed copies (duplicates) a gap is its own doing: a frame it skipped
            # (counted there) or one it had no output for
            if f.frame > tr.last + 1 and tr.dup_epoch != epoch:
                self.count_lost(topic, f.frame - tr.last - 1)
            tr.epoch = epoch
        if f.frame > tr.last:
            tr.last = f.frame
        if f.frame in self.skip.get(topic, ()):
            # the frame this node raised on twice: re-sent, it would crash it again. Its
            # consumers count a gap only at this incarnation's first frame: before it sent
            # anything they count this one; after, or with no consumer, it is counted here
            log.warning("[%s] skipping frame %d from %s: the node raised on it twice", self.name, f.frame, topic)
            if self.stats.frames_out or self.pending or not self.outlets:
                self.count_lost(topic, 1)
            return
        self.in_hand = (topic, f.frame)
        outs = deliver(self.node, self.stats, topic, f, tr.last)
        self.in_hand = None
        if outs:
            self.emit(outs)

    def count_lost(self, topic: str, n: int) -> None:
        self.stats.lost += n
        self.stats.lost_from[topic] = self.stats.lost_from.get(topic, 0) + n
        log.warning("[%s] lost %d frame(s) from %s after a restart", self.name, n, topic)


# worker process ------------------------------------------------------------------------

def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the supervisor dies (no orphans even after kill -9)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)          # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def worker_main(plan_json: str | None = None) -> None:
    """Entry of a node process: `python -c "...worker_main()" PLAN_JSON`, or called with the
    plan by a process forked from the forkserver (stream/forkserver.py)."""
    plan = Plan(**json.loads(sys.argv[1] if plan_json is None else plan_json))
    _die_with_parent()
    if os.getppid() != plan.parent_pid:
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the supervisor stops us, in order

    def on_term(_signum, _frame):                    # its last resort: still tear the node down
        raise Stopped("SIGTERM")
    signal.signal(signal.SIGTERM, on_term)
    logging.basicConfig(level=int(os.environ.get("PLANTED_LOG_LEVEL", logging.INFO)),
                        format="planted: %(message)s", stream=sys.stderr)
    ctx = zmq.Context()
    try:
        prof_dir = os.environ.get("PLANTED_PROFILE")     # a developer's switch: cProfile per node
        if prof_dir:
            import cProfile
            prof = cProfile.Profile(time.thread_time)   # CPU, not wall: the machine may be shared
            rc = prof.runcall(NodeRunner(plan, ctx).run)
            prof.dump_stats(os.path.join(prof_dir, f"{plan.spec['name']}.{plan.epoch}.prof"))
        else:
            rc = NodeRunner(plan, ctx).run()
    except PlantedError as e:
        log.error("[%s] %s", plan.spec["name"], e)
        rc = 1
    ctx.term()
    sys.stderr.flush()
    os._exit(rc)
