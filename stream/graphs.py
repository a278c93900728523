"""Graph files: TOML -> a validated Graph, checked whole before any socket opens.

    [runtime]                        # optional; every key optional
    mode = "processes"               # direct | threads | processes
    flow = "fast"                    # fast (lossless replay) | live (latest wins)

    [nodes.source]
    class = "planted.nodes.jsonl_io:JsonlSource"
    spec = "take.jsonl"              # optional: built with Class.from_spec(spec, **params)
    [nodes.cleanup]
    class = "planted.nodes.cleanup:CleanupNode"
    inputs = ["source"]              # topics; a node's output topic is its name
    params = { max_gap = 3 }         # keyword arguments of the class
    per_track = true                 # optional: one instance per person (stream/people.py)

Unknown keys get the closest known name as a hint; unknown topics and cycles are errors.
"""
from __future__ import annotations

import logging
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from . import options
from .errors import ConfigError
from .options import RunOptions
from .specs import SINKS, SOURCES, STAGES, load_class, split_spec

log = logging.getLogger("planted")

MODES = ("direct", "threads", "processes")
FLOWS = ("fast", "live")
TOP_KEYS = ("name", "description", "runtime", "nodes")
NODE_KEYS = ("class", "params", "inputs", "spec", "per_track")
RUNTIME_KEYS = {"mode": str, "flow": str, "transport": str, "host": str, "remote": bool,
                "curve": (bool, str), "hwm": int, "stats_every_s": (int, float),
                "max_restarts": int, "heartbeat_timeout_s": (int, float)}
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]{0,63}$")


@dataclass
class RuntimeOptions:
    mode: str = "processes"
    flow: str = "live"
    transport: str = "ipc"          # processes mode: ipc:// (private temp dir) or tcp://host
    host: str = "127.0.0.1"
    remote: bool = False            # allow a non-loopback host
    curve: bool | str = False       # True: fresh CURVE keys; a folder: its server.key_secret
    hwm: int = 1000                 # messages queued per link (memory bound; back-pressure point)
    stats_every_s: float = 5.0      # live: print the stats table this often (0: only at exit)
    max_restarts: int = 3           # per node, then the run fails
    heartbeat_timeout_s: float = 10.0


@dataclass
class NodeSpec:
    name: str
    cls: str                                   # "module:Class"
    params: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)
    spec: str | None = None
    per_track: bool = False                    # one instance per person track (stream/people.py)

    def to_dict(self) -> dict:
        return {"name": self.name, "cls": self.cls, "params": self.params,
                "inputs": self.inputs, "spec": self.spec, "per_track": self.per_track}

    def build(self, run: RunOptions | None = None):
        """The node object, built in the process that runs it: `Class.from_spec(spec, run,
        **params)` for an endpoint spec, else `Class(**params)` (run-wide options reach
        only from_spec, never a node's own parameters)."""
        klass = load_class(self.cls)
        if self.per_track:
            return self._per_track(klass, run)
        try:
            if self.spec is not None:
                node = klass.from_spec(self.spec, run or RunOptions(), **self.params)
            else:
                node = klass(**self.params)
        except TypeError as e:
            raise ConfigError(f"{self.cls}: {e}") from None
        node.name = self.name
        if not hasattr(node, "frames"):          # (a source takes fast from from_spec)
            node.fast = bool(run is not None and run.fast)   # so live-only policies (recon's `behind`) stay off
        return node

    def _per_track(self, klass, run: RunOptions | None):
        """A PerTrack of this node: one instance per track; a sink with `per_track_spec`
        (bvh: a file per track, vmc: a port per slot) gets its spec made per track."""
        from .people import PerTrack
        hook = getattr(klass, "per_track_spec", None)

        def make(track: int, slot: int):
            spec = self.spec if self.spec is None or hook is None else hook(self.spec, track, slot)
            return NodeSpec(self.name, self.cls, self.params, self.inputs, spec).build(run)
        node = PerTrack(make, sink=callable(getattr(klass, "write", None)))   # a Sink: route only
        node.name = self.name
        return node


@dataclass
class Graph:
    nodes: dict                                # name -> NodeSpec, in topological order
    runtime: RuntimeOptions = field(default_factory=RuntimeOptions)
    name: str = "graph"

    def consumers(self, topic: str) -> list[str]:
        return [n for n, s in self.nodes.items() if topic in s.inputs]

    def sources(self) -> list[str]:
        return [n for n, s in self.nodes.items() if not s.inputs]


_hint = options.hint


def _check_keys(table: dict, known, where: str) -> None:
    for k in table:
        if k not in known:
            raise ConfigError(f"{where}: unknown key {k!r}{_hint(k, known)}; known: {', '.join(known)}")


def _toposort(nodes: dict, where: str) -> list[str]:
    """Depth-first order; a cycle is reported as its path."""
    order, state = [], {}

    def visit(n, path):
        if state.get(n) == "done":
            return
        if state.get(n) == "open":
            cyc = path[path.index(n):] + [n]
            raise ConfigError(f"{where}: cycle {' -> '.join(cyc)}")
        state[n] = "open"
        for up in nodes[n].inputs:
            visit(up, path + [n])
        state[n] = "done"
        order.append(n)

    for n in nodes:
        visit(n, [])
    return order


def _check_ports(name: str, klass, s: NodeSpec, available: dict, where: str):
    """The arrays `name` passes on; ConfigError if it reads one that nothing upstream emits."""
    ups = [available[u] for u in s.inputs]
    have = None if any(u is None for u in ups) else set().union(*ups)
    for group in getattr(klass, "reads", ()):
        if have is not None and not have & set(group):
            maker = next((f"the {n} stage ({c}) " for n, c in STAGES if set(group) & set(
                getattr(load_class(c), "emits", None) or ())), "")
            raise ConfigError(f"{where}: {s.cls} reads {' or '.join(group)}, which nothing upstream of it "
                              f"({', '.join(s.inputs)}) emits; add {maker or 'a node that emits it '}before it")
    emits = getattr(klass, "emits", None)
    return None if have is None or emits is None else have | set(emits)


def from_dict(data: dict, where: str = "graph", check_classes: bool = True) -> Graph:
    _check_keys(data, TOP_KEYS, where)
    rt = data.get("runtime", {})
    if not isinstance(rt, dict):
        raise ConfigError(f"{where}: [runtime] must be a table")
    _check_keys(rt, RUNTIME_KEYS, f"{where} [runtime]")
    for k, v in rt.items():
        if not isinstance(v, RUNTIME_KEYS[k]) or (RUNTIME_KEYS[k] is int and isinstance(v, bool)):
            raise ConfigError(f"{where} [runtime]: {k} = {v!r} has the wrong type")
    runtime = RuntimeOptions(**rt)
    for key, allowed in (("mode", MODES), ("flow", FLOWS), ("transport", ("ipc", "tcp"))):
        val = getattr(runtime, key)
        if val not in allowed:
            raise ConfigError(f"{where} [runtime]: {key} = {val!r}{_hint(val, allowed)}; "
                              f"one of {', '.join(allowed)}")
    raw = data.get("nodes")
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f"{where}: no [nodes.NAME] tables")
    nodes = {}
    for name, t in raw.items():
        w = f"{where} [nodes.{name}]"
        if not NAME_RE.match(name):
            raise ConfigError(f"{w}: node names are letters, digits, _ and -, at most 64")
        if not isinstance(t, dict):
            raise ConfigError(f"{w}: must be a table")
        _check_keys(t, NODE_KEYS, w)
        cls = t.get("class")
        if not isinstance(cls, str) or not re.match(r"^[\w.]+:\w+$", cls):
            raise ConfigError(f"{w}: class must be \"module:Class\", got {cls!r}")
        inputs, params, spec = t.get("inputs", []), t.get("params", {}), t.get("spec")
        if not isinstance(inputs, list) or not all(isinstance(i, str) for i in inputs):
            raise ConfigError(f"{w}: inputs must be a list of topic names")
        if len(set(inputs)) != len(inputs):
            raise ConfigError(f"{w}: an input topic is listed twice")
        if not isinstance(params, dict):
            raise ConfigError(f"{w}: params must be a table")
        if spec is not None and not isinstance(spec, str):
            raise ConfigError(f"{w}: spec must be a string")
        per_track = t.get("per_track", False)
        if not isinstance(per_track, bool) or (per_track and not inputs):
            raise ConfigError(f"{w}: per_track must be true or false, and only for a node with inputs")
        nodes[name] = NodeSpec(name, cls, dict(params), list(inputs), spec, per_track)
    for name, s in nodes.items():
        for topic in s.inputs:
            if topic not in nodes:
                raise ConfigError(f"{where} [nodes.{name}]: unknown input topic {topic!r}"
                                  f"{_hint(topic, nodes)}; topics are node names: {', '.join(nodes)}")
    order = _toposort(nodes, where)
    g = Graph({n: nodes[n] for n in order}, runtime, str(data.get("name", where)))
    if check_classes:
        check_nodes(g, where)
    return g


def check_nodes(g: Graph, where: str) -> None:
    """Every node's class: Source or not as its inputs say, its parameters against its typed
    options, its ports against what upstream emits. Call it again after changing params."""
    available: dict = {}       # node -> the arrays its output frames carry (None: not known)
    for name, s in g.nodes.items():
        klass = load_class(s.cls)
        available[name] = _check_ports(name, klass, s, available, f"{where} [nodes.{name}]")
        if callable(getattr(klass, "frames", None)) != (not s.inputs):
            what = "is a Source, so it takes no inputs" if s.inputs else "is not a Source, so it needs inputs"
            raise ConfigError(f"{where} [nodes.{name}]: {s.cls} {what}")
        if hasattr(klass, "Options"):           # every planted node declares them (typed options)
            options.check(klass.Options, s.params, f"{where} [nodes.{name}]")
    _check_people(g, where)


def _check_people(g: Graph, where: str) -> None:
    """Downstream of a source with people = N > 1 every node takes a people frame: one
    instance per track (per_track), or a sink that handles everyone itself (takes_people)."""
    many = {n for n, s in g.nodes.items() if not s.inputs and isinstance(s.params.get("people"), int)
            and s.params["people"] > 1}
    for name, s in g.nodes.items():           # topological order: upstream first
        if not s.inputs or not many & set(s.inputs):
            continue
        many.add(name)
        if not s.per_track and not getattr(load_class(s.cls), "takes_people", False):
            raise ConfigError(f"{where} [nodes.{name}]: its input carries several people a frame "
                              f"(people > 1 upstream) and {s.cls} reads one: set per_track = true")


def load(path: str | Path, check_classes: bool = True) -> Graph:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no graph file {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    g = from_dict(data, str(path), check_classes)
    if "name" not in data:
        g.name = path.stem
    return g


def parse_value(text: str):
    """A --param value: a TOML literal (3, 0.5, true, "x", [1, 2]) or else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def standard_graph(source: str, sinks: list[str], params: dict | None = None,
                   stages=STAGES, runtime: RuntimeOptions | None = None, people: int = 1) -> Graph:
    """source -> the STAGES -> every sink.
    params: node name ("source", a stage, a sink's name) -> {key: value}.
    people > 1: the source finds up to that many people (its `people` option), every stage
    keeps one instance per track, and so does every sink with `per_track_spec` (BVH, VMC);
    people frames travel as one message per frame (stream/people.py)."""
    params = {k: dict(v) for k, v in (params or {}).items()}
    kind, arg = split_spec(source, SOURCES, "source")
    asked = params.get("source", {}).get("people", 1)
    if type(asked) is int and asked > people:     # --param source.people=N is --people N
        people = asked
    if people > 1:
        if not hasattr(load_class(SOURCES[kind]).Options, "people"):
            raise ConfigError(f"--people {people}: the {kind} source finds one person; several "
                              "people come from video:, webcam:, oakd, openpose: and the recordings of a --people run")
        params.setdefault("source", {})["people"] = people
    many = people > 1
    nodes = {"source": NodeSpec("source", SOURCES[kind], params.pop("source", {}), [], arg)}
    prev = "source"
    for name, cls in stages:
        nodes[name] = NodeSpec(name, cls, params.pop(name, {}), [prev], per_track=many)
        prev = name
    if not sinks:
        raise ConfigError("no --sink given")
    for spec in sinks:
        kind, arg = split_spec(spec, SINKS, "sink")
        name, i = kind, 2
        while name in nodes:
            name, i = f"{kind}{i}", i + 1
        per = many and hasattr(load_class(SINKS[kind]), "per_track_spec")
        nodes[name] = NodeSpec(name, SINKS[kind], params.pop(name, {}), [prev], arg, per)
    for name, p in params.items():
        if p:
            raise ConfigError(f"--param {name}.{next(iter(p))}: no node {name!r}{_hint(name, nodes)}; "
                              f"nodes: {', '.join(nodes)}")
    data = {"nodes": {n: {k: v for k, v in (("class", s.cls), ("params", s.params), ("inputs", s.inputs),
                                             ("spec", s.spec), ("per_track", s.per_track or None))
                          if v is not None}
                      for n, s in nodes.items()}}
    g = from_dict(data, "standard graph")
    g.runtime = runtime or RuntimeOptions()
    g.name = "standard"
    return g
