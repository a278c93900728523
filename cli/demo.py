"""`planted demo`: the whole pipeline on a bundled real sample, then a summary.

video -> pose (BlazePose) -> clean-up -> contacts -> reconstruction -> a rendered video
with contacts marked, a BVH, an MCAP recording and a JSON-lines file, in processes mode
(one OS process per node, as live) with lossless `--fast` flow. The summary is computed
from the JSON-lines file the run wrote, so it reports what a user gets.
"""
from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

from planted.nodes.recon import QUALITY
from planted.stream import graphs
from planted.stream.errors import ConfigError, SourceError
from planted.stream.paths import TAIJI_VIDEO
from planted.stream.runner import run_graph, stop_signals
from planted.stream.take_stats import foot_speed_mm, take_figures   # noqa: F401 (foot_speed_mm: re-exported)

SAMPLE_VIDEO = TAIJI_VIDEO


def configure(parser) -> None:
    parser.add_argument("--out", default="out/demo", help="folder for the outputs (default out/demo)")
    parser.add_argument("--video", default=str(SAMPLE_VIDEO), help="input video (default: the tai chi sample)")
    parser.add_argument("--frames", type=int, default=0, help="stop after N frames (default: all)")
    parser.add_argument("--mode", choices=graphs.MODES, default="processes", help="runtime mode")
    from planted.cli.run import add_camera_options
    add_camera_options(parser)
    from planted.cli.run import _number
    from planted.stream.people import MAX_PEOPLE
    parser.add_argument("--people", type=_number(1, MAX_PEOPLE, int), default=1, metavar="N",
                        help="capture up to N people (docs/people.md): a BVH per track, a summary per track")
    parser.add_argument("--quality", choices=tuple(QUALITY), default="live",
                        help="live (no look-ahead) or replay (the centred contact model and a 12-frame "
                             "look-ahead: less skate and joint error; docs/recon.md)")


def _frame_count(path: Path) -> int:
    import cv2
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    cap.release()
    return n


def run(args) -> int:
    video = Path(args.video)
    if not video.is_file():
        raise SourceError(f"no sample video at {video}: lay ../shared beside the repository")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    total = args.frames or _frame_count(video)
    files = {"video": out / "preview.mp4", "bvh": out / "motion.bvh",
             "mcap": out / "session.mcap", "jsonl": out / "frames.jsonl"}
    sinks = [f"{k}:{v}" for k, v in files.items()] + [f"progress:{total}"]
    if args.camera_floor is not None and not args.camera:
        raise ConfigError("--camera-floor needs --camera FILE")
    from planted.cli.run import camera_params, layer_params
    camera = camera_params(args.camera, args.camera_floor, "planted.nodes.camera:VideoSource") if args.camera else {}
    params = layer_params(QUALITY[args.quality], {"source": {"max_frames": args.frames}} if args.frames else {},
                          camera)
    g = graphs.standard_graph(f"video:{video}", sinks, params, people=args.people)
    print(f"demo: {video.name}, {total} frames -> {', '.join(s.partition(':')[0] for s in sinks[:-1])} "
          f"in {out}/ ({args.mode} mode, lossless, {args.quality} quality)", file=sys.stderr, flush=True)
    stop = threading.Event()
    t0 = time.monotonic()
    with stop_signals(stop):
        result = run_graph(g, args.mode, True, None, stop)
    elapsed_s = time.monotonic() - t0
    print(result.table(), file=sys.stderr, flush=True)
    if args.people > 1:
        from planted.stream.take_stats import read_jsonl, tracks_in
        n = len({r["frame"] for r in read_jsonl(files["jsonl"])[1]})
        print(f"frames: {n}, speed: {n / elapsed_s:.1f} frames/s end to end ({elapsed_s:.1f} s including start-up)")
        for t in tracks_in(files["jsonl"]):
            lines = [x for x in summary(files["jsonl"], elapsed_s, t).splitlines() if not x.startswith("speed:")]
            print(f"track {t}: " + "\n  ".join(lines))
        made = sorted(out.glob("motion.track*.bvh"))
        print("outputs: " + ", ".join(str(p) for p in [*files.values(), *made] if p.exists()))
        return result.exit_code
    print(summary(files["jsonl"], elapsed_s))
    print("outputs: " + ", ".join(str(p) for p in files.values() if p.exists()))
    return result.exit_code


def summary(jsonl: Path, elapsed_s: float, track: int | None = None) -> str:
    fig = take_figures(jsonl, track)
    n, fps = fig.frames, fig.fps
    person = f"{fig.person_share:.0%}" if fig.person_share is not None else "-"
    lines = [f"frames: {n} ({n / fps:.1f} s of video at {fps:.2f} fps), person found in {person}",
             f"speed: {n / elapsed_s:.1f} frames/s end to end ({n / fps / elapsed_s:.2f}x real time, "
             f"{elapsed_s:.1f} s including start-up)"]
    if fig.contact_share is not None:
        share = ", ".join(f"{p} {s:.0%}" for p, s in fig.contact_share.items())
        lines.append(f"contacts: in contact {share}; "
                     f"{fig.contacts_per_s:.2f} state changes/s over the 4 foot points")
    skate = [f"{what} {v:.1f} mm/frame" for what, v in (("before (observed 3D)", fig.skate_before_mm),
                                                         ("after (reconstructed)", fig.skate_after_mm))
             if v is not None]
    if skate:
        lines.append("foot skate during detected contact: " + ", ".join(skate))
    return "\n".join(lines)
