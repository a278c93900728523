"""`planted batch INPUTS... --out DIR`: many takes, one output folder each, and a summary.

    planted batch INPUTS... --out DIR [--workers N] [--cluster ADDRESS] [--quality live|replay]
                  [--fps F] [--param NODE.KEY=VALUE ...]

Each take (a video, an OpenPose folder, a .jsonl or .mcap file; a folder argument expands
to the takes under it: planted.stream.batch.find_takes) runs the standard graph in direct
mode, lossless, in a worker process of its own (at most --workers at a time, default the
machine's cores), or as one Ray task on the cluster at --cluster. Outputs: DIR/NAME/ per
take (frames.jsonl, motion.bvh, session.mcap, log.txt, stats.json), and DIR/summary.csv,
DIR/summary.md (the table printed at the end). Finished takes (stats.json, same settings)
are not redone.
Exit status (docs/batch.md): 0 all finished, nothing rejected; 1 nothing could run (no
take finished, no takes, a cluster that cannot be reached); 2 usage; 3 some take failed or
had input rejected (each reported); 4 a take lost frames; 130 interrupted.
"""
from __future__ import annotations

import csv
import logging
import sys
import threading
import time
from pathlib import Path

from planted.stream.batch import (DONE, LOG, OUTPUTS, Job, default_workers, failed_row, find_takes, load_done,
                                  run_local)
from planted.stream.errors import (EXIT_ERROR, EXIT_INTERRUPTED, EXIT_LOST, EXIT_OK, EXIT_REJECTED,
                                   EXIT_USAGE, ConfigError)
from planted.stream.runner import stop_signals

log = logging.getLogger("planted")

# summary columns: row key -> header
COLUMNS = {"take": "take", "status": "status", "frames": "frames",
           "skate_before_mm": "skate before mm/frame", "skate_after_mm": "skate after mm/frame",
           "contacts_per_s": "contact changes/s", "rejects": "rejects", "seconds": "seconds",
           "error": "error"}


def configure(p) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="a video, OpenPose folder, .jsonl or .mcap file, KIND:PATH, or a folder of takes")
    p.add_argument("--out", required=True, metavar="DIR", help="one folder per take, and the summary, here")
    p.add_argument("--workers", type=int, metavar="N",
                   help=f"takes at a time on this machine (default: its cores, {default_workers()})")
    p.add_argument("--cluster", metavar="ADDRESS",
                   help="run on an existing Ray cluster (HOST:PORT of its head, or 'auto'); "
                        "needs pip install 'planted[cluster]'")
    p.add_argument("--fps", type=float, help="frame rate of the OpenPose takes (they carry none; default 30)")
    from planted.nodes.recon import QUALITY
    p.add_argument("--quality", choices=tuple(QUALITY), default="live",
                   help="live (the default, as planted run) or replay (the centred contact model and a "
                        "12-frame look-ahead, made for recordings)")
    p.add_argument("--param", action="append", default=[], metavar="NODE.KEY=VALUE",
                   help="a node parameter for every take, as in planted run (repeatable; over --quality's)")


class ProgressBar:
    """Takes done of total on stderr: redrawn in place on a terminal, a line per take otherwise."""

    def __init__(self, total: int, stream=sys.stderr, width: int = 30):
        self.total, self.stream, self.width = total, stream, width
        self.done = self.failed = 0
        self.t0 = time.monotonic()
        self.tty = stream.isatty()
        self.shown = False

    def line(self) -> str:
        fill = int(round(self.width * self.done / max(self.total, 1)))
        el = int(time.monotonic() - self.t0)
        failed = f", {self.failed} failed" if self.failed else ""
        return (f"[{'#' * fill}{'.' * (self.width - fill)}] {self.done}/{self.total} takes{failed}, "
                f"{el // 60}:{el % 60:02d}")

    def draw(self) -> None:
        if self.tty:
            self.stream.write(f"\r{self.line()}\x1b[K")
            self.stream.flush()
            self.shown = True

    def print(self, text: str) -> None:
        """A line above the bar."""
        if self.tty and self.shown:
            self.stream.write("\r\x1b[K")
        self.stream.write(text + "\n")
        self.draw()

    def advance(self, failed: bool) -> None:
        self.done += 1
        self.failed += failed
        if self.tty:
            self.draw()
        else:
            self.print(self.line())

    def close(self) -> None:
        if self.tty and self.shown:
            self.stream.write("\n")
            self.stream.flush()


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def markdown(rows: list[dict]) -> str:
    head = list(COLUMNS.values())
    body = [[_fmt(r.get(k)) for k in COLUMNS] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    numeric = {i for i, k in enumerate(COLUMNS) if k not in ("take", "status", "error")}

    def line(cells):
        return "| " + " | ".join(c.rjust(w) if i in numeric else c.ljust(w)
                                 for i, (c, w) in enumerate(zip(cells, widths))) + " |"
    rule = "|" + "|".join(("-" * (w + 1) + ":") if i in numeric else ("-" * (w + 2))
                          for i, w in enumerate(widths)) + "|"
    return "\n".join([line(head), rule, *map(line, body)])


def totals(rows: list[dict], wall_s: float) -> str:
    by = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed", "interrupted")}
    frames = sum(r["frames"] for r in rows if r["status"] == "done")
    rate = (f", {by['done'] / wall_s * 60:.1f} takes/min, {frames / wall_s:.1f} frames/s"
            if by["done"] and wall_s > 0 else "")
    parts = [f"{n} {s}" for s, n in by.items() if n]
    return (f"{len(rows)} takes: {', '.join(parts)}; rejected inputs {sum(r['rejects'] for r in rows)}; "
            f"{wall_s:.1f} s{rate}")


def write_summary(out: Path, rows: list[dict], wall_s: float) -> None:
    with open(out / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[*COLUMNS, "cpu_s", "lost", "exit_code", "input"], extrasaction="ignore")
        w.writeheader()
        w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
    (out / "summary.md").write_text(markdown(rows) + "\n\n" + totals(rows, wall_s) + "\n")


def exit_code(rows: list[dict], interrupted: bool) -> int:
    if interrupted:
        return EXIT_INTERRUPTED
    if not any(r["status"] in ("done", "skipped") for r in rows):
        return EXIT_ERROR
    if any(r.get("lost") for r in rows):
        return EXIT_LOST
    if any(r["status"] not in ("done", "skipped") or r.get("rejects") for r in rows):
        return EXIT_REJECTED
    return EXIT_OK


def report(bar: ProgressBar, row: dict, out: Path) -> None:
    """One line for a take that failed or had input rejected (the rest shows in the bar)."""
    if row["status"] not in ("done", "skipped"):
        bar.print(f"planted: rejected: take {row['take']} ({row['input']}): {row['error']}")
    elif row["status"] == "done" and row["rejects"]:
        first = (row.get("first_rejects") or ["?"])[0].removeprefix("rejected: ")
        bar.print(f"planted: batch: {row['take']}: {row['rejects']} input(s) rejected, first: {first} "
                  f"(all in {out / row['take'] / LOG})")


def _drive(args, jobs: list[Job], rows: dict, bar: ProgressBar, out: Path) -> bool:
    """Run the jobs locally or on the cluster, filling `rows` as takes end; True if stopped
    by SIGINT / SIGTERM (the running takes are stopped, what finished is kept)."""
    stop = threading.Event()
    if not jobs:                        # all finished before (or failed at once): no workers, no cluster
        results = (r for r in ())
    elif args.cluster:                  # connect first: ray.init installs a SIGTERM handler of its own
        from planted.stream.batch_ray import run_ray
        results = run_ray(args.cluster, jobs)
    else:
        results = run_local(jobs, args.workers or default_workers())
    try:
        with stop_signals(stop):
            bar.draw()
            try:
                for row in results:
                    if stop.is_set():
                        return True
                    if row is None:
                        bar.draw()
                        continue
                    rows[row["take"]] = row
                    report(bar, row, out)
                    bar.advance(row["status"] != "done")
            finally:
                results.close()         # stops and reaps what still runs
    except KeyboardInterrupt:           # a second Ctrl-C
        return True
    return stop.is_set()


def run(args) -> int:
    from planted.cli.run import layer_params, parse_params
    if args.workers is not None and args.workers < 1:
        print("planted batch: error: --workers must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    try:
        overrides = parse_params(args.param)
    except ConfigError as e:
        print(f"planted batch: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    from planted.nodes.recon import QUALITY
    params = layer_params(QUALITY[args.quality], overrides)
    out = Path(args.out).resolve()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {args.out}: cannot make the folder: {e.strerror or e}") from None
    takes = find_takes(args.inputs, exclude=out)
    if overrides:                       # a misspelt --param fails here, once, not in every take
        from planted.stream.graphs import standard_graph
        first = next((t for t in takes if t.spec), None)
        if first is not None:
            standard_graph(first.spec, [f"{k}:{out / n}" for k, n in OUTPUTS.items()], params)
    opts = {"fps": args.fps} if args.fps else {}      # used by sources with no clock (OpenPose) only
    rows: dict[str, dict] = {}
    jobs = []
    for t in takes:
        done = load_done(out, t, params, opts)
        if done is not None:
            rows[t.name] = dict(done, status="skipped")
        elif t.error:                       # a missing path: no worker needed to say so
            rows[t.name] = failed_row(t, t.error)
        else:
            jobs.append(Job(t, str(out), params, opts))
    workers = args.workers or default_workers()
    where = f"Ray cluster {args.cluster}" if args.cluster else f"{min(workers, max(len(jobs), 1))} worker(s)"
    before = sum(r["status"] == "skipped" for r in rows.values())
    print(f"batch: {len(takes)} take(s), {before} finished before (not redone), {len(jobs)} to run "
          f"on {where} -> {out}/", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    bar = ProgressBar(len(takes))
    for row in rows.values():
        report(bar, row, out)
        bar.done += 1
        bar.failed += row["status"] == "failed"
    try:
        interrupted = _drive(args, jobs, rows, bar, out)
    finally:
        bar.close()
    wall_s = time.monotonic() - t0
    ordered = [rows.get(t.name) or {"take": t.name, "input": t.spec or t.where, "status": "interrupted",
                                     "frames": 0, "rejects": 0, "error": "not finished"} for t in takes]
    if takes:
        write_summary(out, ordered, wall_s)
        print(markdown(ordered))
        print(totals(ordered, wall_s))
        print(f"summary: {out / 'summary.csv'}, {out / 'summary.md'}; a take's outputs: {out}/TAKE/ "
              f"({DONE} marks it finished)")
    else:
        print(f"planted: error: no takes in {' '.join(args.inputs)}", file=sys.stderr)
    code = exit_code(ordered, interrupted)
    if interrupted:
        print("planted: interrupted; unfinished takes are redone on the next run", file=sys.stderr)
    return code
