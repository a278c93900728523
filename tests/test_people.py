"""Several people at once (`--people N`, stream/people.py): people frames on the wire, one node
per track with outputs merged in order, openpose:DIR with several people, a crossing without an
identity switch, and N = 2 end to end through every sink (processes mode, real UDP)."""
from __future__ import annotations

import json
import socket

import cv2
import numpy as np
import pytest

from planted.nodes.base import Node
from planted.nodes.openpose_source import OpenPoseSource
from planted.nodes.vmc import VmcDecoder
from planted.offline.eval_tracking import crossing, hips_x, person, write_openpose
from planted.stream import graphs
from planted.stream.messages import Frame, decode, encode
from planted.stream.people import PerTrack, pack, unpack
from planted.stream.recording import read_recording
from planted.stream.runner import run_graph


def _person(i: int, track: int, slot: int, x: float) -> Frame:
    return Frame(i, i * 33_000_000, arrays={"keypoints2d": person(x, 400)},
                 meta={"track": track, "slot": slot, "tracking": "tracked"})


def test_people_frame_round_trips_the_wire():
    f = pack(Frame(7, 10, source="s"), [_person(7, 3, 0, 500), _person(7, 5, 1, 1200)])
    g = decode(encode(f))
    back = unpack(g)
    assert g.meta["tracks"] == [3, 5] and [p.meta["track"] for p in back] == [3, 5]
    assert [p.frame for p in back] == [7, 7]
    np.testing.assert_array_equal(back[1]["keypoints2d"], f.arrays["keypoints2d.1"])
    assert unpack(Frame(1, 0)) == [Frame(1, 0)]           # an ordinary frame is left alone


class Delay(Node):
    """Holds `k` frames back (a stage with lag), counts what it saw."""

    def __init__(self, k: int):
        super().__init__()
        self.k, self.held = k, []

    def process(self, frame):
        self.counters["seen"] += 1
        self.held.append(frame.copy(meta={**frame.meta, "by": id(self)}))
        return [self.held.pop(0)] if len(self.held) > self.k else []

    def flush(self):
        out, self.held = self.held, []
        return out


def test_per_track_keeps_one_node_per_track_and_merges_in_order():
    made = []

    def make(track, slot):
        made.append((track, slot))
        return Delay(2 if track == 1 else 0)                 # track 1 lags two frames

    pt = PerTrack(make)
    pt.setup()                                               # one instance ready before the first person
    assert made == [(-1, 0)] and pt.counters["tracks"] == 0
    out = []
    for i in range(6):
        people = [_person(i, 0, 0, 500)] + ([_person(i, 1, 1, 900)] if i < 4 else [])
        out += pt.process(pack(Frame(i, i), people))
    out += pt.flush()
    assert made == [(-1, 0), (1, 1)]                         # track 0 took the one made at set-up
    assert [f.frame for f in out] == list(range(6))           # in order, each once
    assert [f.meta["tracks"] for f in out] == [[0, 1]] * 4 + [[0], [0]]
    # each person's frames came from its own instance
    assert len({p.meta["by"] for f in out for p in unpack(f) if p.meta["track"] == 0}) == 1
    assert pt.counters["seen"] == 10 and pt.counters["tracks"] == 2
    pt.nodes[0].counters["e2e_latency_p50_us"] = 70
    pt._ended["e2e_latency_p50_us"] = 90
    assert pt.counters["e2e_latency_p50_us"] == 90          # a percentile: the largest, not a sum
    assert 1 not in pt.nodes                                 # track 1 ended at frame 4: flushed, torn down



def test_openpose_source_reads_every_person_up_to_n(tmp_path):
    rng = np.random.default_rng(0)
    seq = [[person(400, 300, rng=rng), person(1000, 420, rng=rng), person(1600, 250, rng=rng)]
           for _ in range(10)]
    write_openpose(tmp_path, seq)
    frames = list(OpenPoseSource(str(tmp_path), people=2, width=1920, height=1080, fast=True).frames())
    assert len(frames) == 10
    for f in frames:
        ps = unpack(f)
        assert sorted(p.meta["slot"] for p in ps) == [0, 1]
        assert all(p.meta["people"] == 3 for p in ps)
    xs = {p.meta["track"]: hips_x(p["keypoints2d"]) for p in unpack(frames[-1])}
    # the two most prominent over the take (largest and most central): the middle and the left one
    assert sorted(round(x, -2) for x in xs.values()) == [400, 1000]
    assert [s for p in unpack(frames[0]) for s in [p.meta["tracking"]]] == ["new", "new"]
    assert {p.meta["tracking"] for f in frames[1:] for p in unpack(f)} == {"tracked"}


@pytest.mark.parametrize("seed", range(3))
def test_openpose_two_people_cross_without_identity_switch(tmp_path, seed):
    """A walks right, B (nearer) walks left in front of A at frame 60 and leaves; both are
    captured, each slot keeps its person: A's hips at 300 + 10 f, B's at 1900 - 25 (f - 20)."""
    rng = np.random.default_rng(seed)
    write_openpose(tmp_path, crossing(rng, occlude=(0, 0)))
    frames = list(OpenPoseSource(str(tmp_path), people=2, width=1920, height=1080, fast=True).frames())
    who: dict[int, set] = {}
    for i, f in enumerate(frames):
        for p in unpack(f):
            kp = p["keypoints2d"]
            if kp[:, 2].any():
                xa, xb, x = 300 + 10 * i, 1900 - 25 * (i - 20), hips_x(kp)
                if abs(xa - xb) < 30:
                    continue                                    # the hips overlap: either is right
                name = "A" if abs(x - xa) < 15 else "B" if abs(x - xb) < 15 else "?"
                who.setdefault(p.meta["track"], set()).add(name)
    assert sorted(map(sorted, who.values())) == [["A"], ["B"]]      # two tracks, one person each


def _free_port_pair() -> tuple[socket.socket, socket.socket]:
    for _ in range(50):
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.bind(("127.0.0.1", 0))
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            b.bind(("127.0.0.1", a.getsockname()[1] + 1))
            return a, b
        except OSError:
            a.close(), b.close()
    raise RuntimeError("no two consecutive free UDP ports on 127.0.0.1")


def _vmc_frames(sock: socket.socket) -> list:
    sock.settimeout(0.2)
    dec, out = VmcDecoder(), []
    while True:
        try:
            out += dec.feed(sock.recv(65535))
        except socket.timeout:
            return out


def test_two_people_end_to_end_through_every_sink(tmp_path):
    rng = np.random.default_rng(0)
    n = 40
    write_openpose(tmp_path / "op", [[person(500 + 3 * f, 400, 880, rng), person(1400 - 3 * f, 450, 900, rng)]
                             for f in range(n)])
    out = tmp_path / "out"
    a, b = _free_port_pair()
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    try:
        sinks = [f"jsonl:{out}/f.jsonl", f"mcap:{out}/s.mcap", f"bvh:{out}/m.bvh",
                 f"vmc:127.0.0.1:{a.getsockname()[1]}", f"video:{out}/p.mp4", f"progress:{n}"]
        g = graphs.standard_graph(f"openpose:{tmp_path / 'op'}", sinks,
                                  {"source": {"width": 1920, "height": 1080},
                                   "video": {"width": 320, "height": 180}}, people=2)
        assert [s.per_track for s in g.nodes.values()] == [False, True, True, True, False, False, True, True,
                                                           False, False]
        res = run_graph(g, "direct", True)
        assert res.exit_code == 0, res.table()
        got = {"A": _vmc_frames(a), "B": _vmc_frames(b)}
    finally:
        a.close(), b.close()
    lines = [json.loads(x) for x in (out / "f.jsonl").read_text().splitlines()[1:]]
    assert len(lines) == 2 * n and [x["frame"] for x in lines] == [i for i in range(n) for _ in (0, 1)]
    tracks = {x["meta"]["track"] for x in lines}
    assert len(tracks) == 2
    # each track is one person all through: its keypoints move one way, the other's the other,
    # and its reconstruction stays on its own side of the camera (never the other person's state).
    # (Not the root's motion: these people glide with their feet on the floor, so their feet
    # are held where they stand, and the body mostly with them since the stage-2 pose prior.)
    hips = {t: np.array([x["keypoints2d"][8][0] for x in lines if x["meta"]["track"] == t]) for t in tracks}
    assert sorted(np.sign(h[-1] - h[0]) for h in hips.values()) == [-1, 1], hips
    roots = {t: np.array([x["root"][0] for x in lines if x["meta"]["track"] == t]) for t in tracks}
    sides = [np.sign(r) for r in roots.values()]
    assert all((s == s[0]).all() for s in sides) and sides[0][0] != sides[1][0], roots
    from planted.stream.take_stats import take_figures, tracks_in
    assert sorted(tracks_in(out / "f.jsonl")) == sorted(tracks)             # planted demo --people: per track
    assert [take_figures(out / "f.jsonl", t).frames for t in tracks] == [n, n]
    msgs = [m for m in read_recording(out / "s.mcap")]
    assert len(msgs) == 2 * n
    for t in tracks:
        assert (out / f"m.track{t}.bvh").is_file()
        text = (out / f"m.track{t}.bvh").read_text()
        assert f"Frames: {n}" in text
    assert len(got["A"]) == n and len(got["B"]) == n                # a port per slot, every frame
    ra = np.array([f.root[0] for f in got["A"]])
    rb = np.array([f.root[0] for f in got["B"]])
    assert np.abs(ra - rb).max() > 0.1                              # two different people
    assert res.nodes["progress"]["in"] == n
    cap = cv2.VideoCapture(str(out / "p.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    cap.release()


def test_per_track_spec_survives_the_process_boundary(tmp_path):
    """processes mode rebuilds each node from NodeSpec.to_dict() in its own process."""
    g = graphs.standard_graph(f"openpose:{tmp_path}", [f"bvh:{tmp_path}/m.bvh", "vmc:127.0.0.1:40000"], people=3)
    for name in ("cleanup", "contacts", "recon", "bvh", "vmc"):
        node = graphs.NodeSpec(**g.nodes[name].to_dict()).build()
        assert isinstance(node, PerTrack), name
    assert graphs.NodeSpec(**g.nodes["source"].to_dict()).build().people == 3
    same = graphs.standard_graph(f"openpose:{tmp_path}", ["progress"], {"source": {"people": 2}})
    assert same.nodes["recon"].per_track                 # --param source.people=2 is --people 2
    bvh = g.nodes["bvh"]
    assert type(graphs.load_class(bvh.cls).per_track_spec(bvh.spec, 7, 1)) is str
    assert graphs.load_class(bvh.cls).per_track_spec(f"{tmp_path}/m.bvh", 7, 1) == f"{tmp_path}/m.track7.bvh"
    assert graphs.load_class(g.nodes["vmc"].cls).per_track_spec("127.0.0.1:40000", 7, 2) == "127.0.0.1:40002"


def test_camera_front_end_finds_two_people_and_keeps_them(tmp_path):
    """Two people in one 1280x720 image (the tai chi performer beside a mirrored copy of
    themselves): both found by the first frame's detector, then followed region by region
    in their slots, no detector run after the first frame."""
    from planted.nodes.pose import BlazePose
    from planted.nodes.pose_people import MultiPose
    from planted.stream.layout import INDEX
    from planted.stream.messages import Camera
    from planted.stream.paths import TAIJI_VIDEO
    from tests.conftest import need
    need(TAIJI_VIDEO)
    cap = cv2.VideoCapture(str(TAIJI_VIDEO))
    mp = MultiPose(BlazePose("full"), 2)
    got = []
    for _ in range(8):
        img = cap.read()[1][:, 320:960]
        two = np.hstack([img, cv2.flip(img, 1)])
        got.append(mp(two, Camera.from_fov(1280, 720, 60)))
    cap.release()
    assert [d for _, _, d in got] == [True] + [False] * 7
    for i, (people, _, _) in enumerate(got):
        assert [(s, st) for s, _, _, st in people] == [(0, "new" if i == 0 else "tracked"), (1, "new" if i == 0 else "tracked")]
        xs = sorted(r.keypoints2d[INDEX["MidHip"], 0] for _, _, r, _ in people)
        assert xs[0] < 640 < xs[1]                                   # one each side
    assert {t for people, _, _ in got for _, t, _, _ in people} == {0, 1}


def test_cli_people_option(tmp_path, capsys):
    from planted.cli.main import main
    rng = np.random.default_rng(2)
    write_openpose(tmp_path / "op", [[person(500, 400, rng=rng), person(1400, 450, rng=rng)] for _ in range(12)])
    out = tmp_path / "out"
    out.mkdir()                                   # bvh: the folder must exist, as with one person
    assert main(["run", "--source", f"openpose:{tmp_path / 'op'}", "--people", "2", "--fast", "--mode",
                 "direct", "--sink", f"bvh:{out}/m.bvh"]) == 0
    assert "[one per track]" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["m.track0.bvh", "m.track1.bvh"]
    with pytest.raises(SystemExit) as e:
        main(["run", "--source", "openpose:x", "--people", "0", "--sink", "progress"])
    assert e.value.code == 2


def test_preview_draws_everyone_in_their_track_colour():
    from planted.render.loop import RenderLoop
    from planted.render.overlay import SEP, overlay_lines
    from planted.render.scene import Scene
    from tests.testpose import tpose_frame
    persons = []
    for slot, (track, dx) in enumerate(((0, -0.8), (1, 0.8))):
        f = tpose_frame()
        j = f["joints"].copy()
        j[:, 0] += dx
        persons.append(Frame(0, 0, arrays={**f.arrays, "joints": j},
                             meta={**f.meta, "track": track, "slot": slot, "tracking": "tracked"}))
    frame = pack(Frame(0, 0), persons)
    scene = Scene(640, 360)
    try:
        img = RenderLoop(640, 360, emit=lambda *_: None).draw(scene, frame, True).astype(int)
    finally:
        scene.release()
    b, g, r = img[..., 0], img[..., 1], img[..., 2]
    yellow = np.nonzero((r > 1.6 * b) & (g > 1.6 * b) & (r > 120))[1]      # track 0
    cyan = np.nonzero((b > 1.6 * r) & (g > 1.6 * r) & (b > 120))[1]        # track 1
    assert len(yellow) > 200 and len(cyan) > 200
    assert yellow.mean() + 50 < cyan.mean()                                # track 0 is the one on the left
    assert [x.replace(SEP, "  ") for x in overlay_lines(frame, {}) if x.startswith("slot")] == [
        "slot 0  track 0  tracked  left_toe ON  left_heel ON  right_toe off  right_heel off",
        "slot 1  track 1  tracked  left_toe ON  left_heel ON  right_toe off  right_heel off"]


@pytest.mark.parametrize("kind", ["jsonl", "mcap"])
def test_a_people_recording_replays_as_people_or_as_the_first_person(tmp_path, kind):
    from planted.nodes.jsonl_io import JsonlSink, JsonlSource
    from planted.nodes.mcap_io import McapSink, McapSource
    Sink, Source = (JsonlSink, JsonlSource) if kind == "jsonl" else (McapSink, McapSource)
    sink = Sink(str(tmp_path / f"p.{kind}"))
    sink.setup()
    for i in range(5):
        people = [_person(i, 4, 0, 500), _person(i, 9, 1, 1200)] if i != 2 else []
        sink.write(pack(Frame(i, i * 33_000_000), people))
    sink.teardown()
    if kind == "jsonl":
        lines = (tmp_path / "p.jsonl").read_text().splitlines()
        assert len(lines) == 1 + 4 * 2 + 1                     # the header, 2 a frame, 1 for nobody
    else:
        assert len(list(read_recording(tmp_path / "p.mcap"))) == 4 * 2 + 1
    both = list(Source(str(tmp_path / f"p.{kind}"), people=2, fast=True).frames())
    assert [f.meta["tracks"] for f in both] == [[4, 9], [4, 9], [], [4, 9], [4, 9]]
    np.testing.assert_array_equal(unpack(both[3])[1]["keypoints2d"], person(1200, 400))
    src = Source(str(tmp_path / f"p.{kind}"), fast=True)
    first = list(src.frames())
    assert [f.frame for f in first] == list(range(5)) and src.counters["other_people"] == 4
    assert [f.meta.get("track") for f in first] == [4, 4, None, 4, 4]
    assert not first[2]["keypoints2d"][:, 2].any()            # nobody: every keypoint missing


def test_camera_front_end_two_people_cross_without_identity_switch():
    """Real images (offline/eval_tracking.py camera_crossing): B walks in front of A and covers
    them; A is lost while covered, then reacquired under the same id; no track is ever both."""
    from planted.offline.eval_tracking import camera_crossing
    from planted.stream.paths import TAIJI_VIDEO
    from tests.conftest import need
    need(TAIJI_VIDEO)
    res = camera_crossing(frames=40)
    assert res["switches"] == 0 and res["tracks"] == 2, res
    assert res["a_states"]["reacquired"] == 1 and res["a_states"]["lost"] > 0 and res["a_share"] > 0.9, res


def test_camera_front_end_track_ids_keep_counting_after_a_reset():
    """A reset (a new take) forgets the tracks, not the ids: downstream, the next person must
    not continue the state of someone who had the same id."""
    from planted.nodes import tracking
    from planted.nodes.pose_people import MultiPose

    class NoModel:                                   # finds nobody: only the policy runs
        def landmarks(self, *a):
            return None

        def detect_all(self, image):
            return []
    mp = MultiPose(NoModel(), 2)
    mp.tracker = tracking.Tracker(30.0)
    mp.crowd = tracking.Crowd(mp.tracker, 2)
    mp.crowd.step([person(500, 400), person(1200, 400)])     # tracks 0 and 1
    mp.reset()
    mp(np.zeros((720, 1280, 3), np.uint8), None)
    assert mp.tracker.next_id == 2


@pytest.mark.parametrize("meta, why", [
    ({"tracks": ["a"], "persons": [{}]}, "not a track id"),
    ({"tracks": [1, 2], "persons": [{}]}, "one map per entry"),
    ({"tracks": [1], "persons": [{"tracking": "gone"}]}, r"persons\[0\]: tracking 'gone'"),
    ({"tracks": [1], "persons": [{"lag_frames": "3"}]}, r"persons\[0\]: lag_frames is str"),
])
def test_a_malformed_people_frame_is_rejected_at_the_edge(meta, why):
    from planted.stream.errors import BadMessage
    with pytest.raises(BadMessage, match=why):
        decode(encode(Frame(0, 0, meta=meta)))


@pytest.mark.parametrize("name, a, why", [
    ("keypoints2d.1", np.zeros((3, 3), np.float32), r"keypoints2d.1 is float32\[3, 3\]"),
    ("joints.0", np.full((25, 3), 1e9, np.float32), "beyond"),
    ("keypoints2d.0", np.full((25, 3), 2.0, np.float32), "keypoints2d.0 confidence outside"),
])
def test_a_people_frames_arrays_follow_the_fixed_rules(name, a, why):
    from planted.stream.errors import BadMessage
    f = pack(Frame(0, 0), [_person(0, 3, 0, 500), _person(0, 4, 1, 900)])
    f.arrays[name] = a
    with pytest.raises(BadMessage, match=why):
        decode(encode(f))
    decode(encode(pack(Frame(0, 0), [_person(0, 3, 0, 500)])))        # a good one passes


def test_a_graph_file_with_several_people_needs_per_track_stages(tmp_path):
    nodes = {"source": {"class": "planted.nodes.openpose_source:OpenPoseSource", "spec": str(tmp_path),
                        "params": {"people": 2}},
             "cleanup": {"class": "planted.nodes.cleanup:CleanupNode", "inputs": ["source"]},
             "out": {"class": "planted.nodes.jsonl_io:JsonlSink", "inputs": ["cleanup"], "spec": "x.jsonl"}}
    with pytest.raises(graphs.ConfigError, match=r"\[nodes.cleanup\]: its input carries several people"):
        graphs.from_dict({"nodes": nodes})
    nodes["cleanup"]["per_track"] = True
    graphs.from_dict({"nodes": nodes})                          # the JSON-lines sink takes people itself


def test_the_example_people_graph_loads():
    from pathlib import Path
    g = graphs.load(Path(__file__).resolve().parents[1] / "graphs" / "people.toml")
    assert g.nodes["source"].params["people"] == 2
    assert [n for n, s in g.nodes.items() if s.per_track] == ["cleanup", "contacts", "recon", "bvh"]
