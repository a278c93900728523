"""`planted run`: a graph file, or the standard graph source -> stages -> sinks.

    planted run GRAPH.toml [--fast] [--mode M] [--param node.key=value ...]
    planted run --source SPEC --sink SPEC [--sink SPEC ...] [--fast] [--fps N]
                [--mode direct|threads|processes] [--lag L] [--foot-lock MODE] [--param ...]
                [--camera FILE[:NAME] [--camera-floor [Z_M]]] [--quality live|replay] [--people N]
Exit status: 0 ok, 1 error, 2 usage, 3 input rejected, 4 frames lost, 130 interrupted.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import threading

from planted.nodes.recon import QUALITY
from planted.stream import graphs
from planted.stream.errors import ConfigError, UsageError
from planted.stream.people import MAX_PEOPLE
from planted.stream.runner import run_graph, stop_signals

log = logging.getLogger("planted")


def _number(lo: float, hi: float, kind=float):
    """argparse type: a finite number in [lo, hi] (a bad one is a usage error, exit 2)."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number in [{lo:g}, {hi:g}]")
        return v
    return parse


def configure(p) -> None:
    from planted.stream.specs import SINKS, SOURCES
    p.epilog = (f"sources: {', '.join(SOURCES)} (kind:ARG, e.g. video:FILE, webcam:N, openpose:DIR)\n"
                f"sinks:   {', '.join(SINKS)} (e.g. bvh:FILE, vmc:HOST:PORT, web:PORT, progress:TOTAL)\n"
                "node options: planted params [NODE]; the README and docs/runtime.md say more.")
    p.add_argument("graph", nargs="?", help="graph TOML file (docs/runtime.md); or use --source/--sink")
    p.add_argument("--source", metavar="SPEC", help="e.g. openpose:DIR, jsonl:FILE, mcap:FILE, webcam:0")
    p.add_argument("--sink", metavar="SPEC", action="append", default=[],
                   help="e.g. jsonl:OUT.jsonl, mcap:OUT.mcap, preview, vmc:HOST:PORT (repeatable)")
    p.add_argument("--fast", action="store_true",
                   help="replay as fast as possible: lossless, every frame once, in order")
    p.add_argument("--fps", type=_number(1e-3, 1e6), help="source frame rate where the source has none (default 30)")
    p.add_argument("--mode", choices=graphs.MODES,
                   help="direct calls, threads over inproc, or one process per node (default)")
    p.add_argument("--transport", choices=("ipc", "tcp"), help="processes mode links (default ipc)")
    p.add_argument("--lag", type=_number(0, 10_000, int), metavar="L", help="recon: emit the frame L steps back (more context)")
    p.add_argument("--foot-lock", choices=("auto", "always", "never", "ground"), help="recon: foot locking")
    p.add_argument("--person", type=_number(0, 1000, int), metavar="N",
                   help="the performer: the N-th most prominent person (default 0; camera and "
                        "openpose sources; docs/pose.md)")
    p.add_argument("--people", type=_number(1, MAX_PEOPLE, int), default=1, metavar="N",
                   help="capture up to N people at once, each with its own track, clean-up, contacts and "
                        "reconstruction; BVH one file per track, VMC one port per slot (default 1; docs/people.md)")
    add_camera_options(p)
    p.add_argument("--quality", choices=tuple(QUALITY), default="live",
                   help="live (default: no look-ahead) or replay (recordings: the centred contact model and "
                        "a 12-frame look-ahead; less skate and joint error, 0.5 s more delay; docs/recon.md)")
    p.add_argument("--param", action="append", default=[], metavar="NODE.KEY=VALUE",
                   help="any node parameter; VALUE is a TOML literal or a plain string (repeatable)")
    p.add_argument("--stats-every", type=_number(0, 1e6), metavar="S", help="live: print stats every S seconds (0: at exit)")


def add_camera_options(p) -> None:
    p.add_argument("--camera", metavar="FILE[:NAME]",
                   help="camera calibration (OpenCV YAML/XML, TOML, Pose2Sim Calib.toml, Qualisys .qca, JSON; "
                        "docs/formats.md): its intrinsics go to the reconstruction (and the pose model)")
    p.add_argument("--camera-floor", type=_number(-1e3, 1e3), nargs="?", const=0.0, metavar="Z_M",
                   help="with --camera extrinsics: the floor is the plane up = Z_M of the calibration's world "
                        "(default 0): camera height, pitch and roll go to the reconstruction as given")


def camera_params(spec: str, floor_z_m: float | None, source_cls: str) -> dict:
    """--camera / --camera-floor -> {node: params}: the recon node's `calibration` (and a floor
    when the file gives one or --camera-floor asks), and `calib` for a pose-model source (its
    3D translation fit needs the same intrinsics)."""
    from planted.stream import calibration
    cal = calibration.load(spec)                  # a bad file fails here, before any node starts
    if source_cls.endswith(":OakdSource"):
        raise ConfigError("--camera: the OAK-D's own factory calibration is used (its depth is in "
                          "that camera); --camera is for the other sources")
    recon: dict = {"calibration": spec}
    if floor_z_m is not None:
        if not cal.has_extrinsics:
            raise ConfigError(f"--camera-floor: {spec} has no extrinsics (rotation, translation)")
        recon["camera_height_m"], recon["camera_pitch_deg"] = cal.floor_pose(floor_z_m)
        recon["camera_roll_deg"] = cal.roll_deg_from_extrinsics()
    elif cal.height_m is not None:
        recon["camera_height_m"] = cal.height_m
        for key, v in (("camera_pitch_deg", cal.pitch_deg), ("camera_roll_deg", cal.roll_deg)):
            if v is not None:
                recon[key] = v
    out = {"recon": recon}
    if source_cls.endswith((":VideoSource", ":WebcamSource")):
        out["source"] = {"calib": spec}
    return out


def parse_params(items: list[str]) -> dict:
    out: dict = {}
    for item in items:
        key, eq, value = item.partition("=")
        node, dot, name = key.partition(".")
        if not (eq and dot and node and name):
            raise UsageError(f"--param {item!r}: want NODE.KEY=VALUE, e.g. cleanup.max_gap_frames=3")
        v = graphs.parse_value(value)
        if isinstance(v, float) and not math.isfinite(v):
            raise UsageError(f"--param {item!r}: want a finite number")
        out.setdefault(node, {})[name] = v
    return out


def layer_params(*layers: dict) -> dict:
    """{node: {key: value}} layers merged in rising precedence (a later layer's key wins)."""
    out: dict = {}
    for layer in layers:
        for node, p in layer.items():
            out.setdefault(node, {}).update(p)
    return out


def build(args) -> graphs.Graph:
    """The graph, with node parameters in rising precedence: the quality mode's, --param,
    then --lag / --foot-lock."""
    params = parse_params(args.param)
    if getattr(args, "person", None) is not None:
        params.setdefault("source", {})["person"] = args.person
    recon = {k: v for k, v in (("lag", args.lag), ("foot_lock", args.foot_lock)) if v is not None}
    if args.camera_floor is not None and not args.camera:
        raise ConfigError("--camera-floor needs --camera FILE")
    quality = getattr(args, "quality", None) or "live"
    if args.graph:
        if args.source or args.sink:
            raise UsageError("give a graph file or --source/--sink, not both")
        if getattr(args, "people", 1) > 1:
            raise UsageError("--people is for --source/--sink; in a graph file set the source's people "
                             "and per_track = true on the stages (docs/people.md)")
        g = graphs.load(args.graph)
        for node, p in QUALITY[quality].items():
            if node not in g.nodes:
                raise ConfigError(f"--quality {quality}: {args.graph} has no node named {node}")
            g.nodes[node].params.update(p)
        for node, p in params.items():
            if node not in g.nodes:
                raise ConfigError(f"--param {node}.{next(iter(p))}: no node {node!r} in {args.graph}"
                                  f"{graphs._hint(node, g.nodes)}")
            g.nodes[node].params.update(p)
        if recon:
            if "recon" not in g.nodes:
                raise ConfigError(f"--lag/--foot-lock: {args.graph} has no node named recon")
            g.nodes["recon"].params.update(recon)
        if args.camera:
            if "recon" not in g.nodes:
                raise ConfigError(f"--camera: {args.graph} has no node named recon")
            src = g.sources()[0] if g.sources() else None
            for node, p in camera_params(args.camera, args.camera_floor,
                                         g.nodes[src].cls if src else "").items():
                g.nodes[src if node == "source" else node].params.update(p)
        graphs.check_nodes(g, f"{args.graph} with --param")     # the overrides are typed too
    else:
        if not args.source or not args.sink:
            raise UsageError("need a graph file, or --source SPEC and at least one --sink SPEC")
        camera = {}
        if args.camera:
            from planted.stream.specs import SOURCES, split_spec
            kind, _ = split_spec(args.source, SOURCES, "source")
            camera = camera_params(args.camera, args.camera_floor, SOURCES[kind])
        merged = layer_params(QUALITY[quality], params, {"recon": recon} if recon else {}, camera)
        g = graphs.standard_graph(args.source, args.sink, merged, people=getattr(args, "people", 1))
    if args.transport:
        g.runtime.transport = args.transport
    if args.stats_every is not None:
        g.runtime.stats_every_s = args.stats_every
    return g


def describe(g: graphs.Graph, mode: str, fast: bool) -> str:
    lines = [f"graph {g.name}: {len(g.nodes)} nodes, {mode} mode, {'fast' if fast else 'live'} flow"]
    for n, s in g.nodes.items():
        src = f" <- {', '.join(s.inputs)}" if s.inputs else ""
        arg = f" ({s.spec})" if s.spec else ""
        lines.append(f"  {n}: {s.cls}{arg}{src}{'  [one per track]' if s.per_track else ''}")
    return "\n".join(lines)


def run(args) -> int:
    g = build(args)         # UsageError: exit 2, ConfigError: exit 1 (planted.cli.main)
    mode = args.mode or (g.runtime.mode if args.graph else "processes")
    fast = args.fast or (bool(args.graph) and g.runtime.flow == "fast")
    print(describe(g, mode, fast), file=sys.stderr, flush=True)
    stop = threading.Event()
    with stop_signals(stop):
        result = run_graph(g, mode, fast, args.fps, stop)
    print(result.table(), file=sys.stderr, flush=True)
    for line in result.events:
        print(f"planted: {line}", file=sys.stderr)
    if result.total("lost"):
        print(f"planted: {result.total('lost')} frame(s) lost after node crashes (exit {result.exit_code})",
              file=sys.stderr)
    elif result.rejected:
        print(f"planted: {result.rejected} input(s) rejected, each logged above (exit {result.exit_code})",
              file=sys.stderr)
    if result.interrupted:
        print("planted: interrupted, stopped cleanly", file=sys.stderr)
    return result.exit_code
