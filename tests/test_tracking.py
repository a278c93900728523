"""Tracks and the performer (nodes/tracking.py) on synthetic people: crossings, a 1 s occlusion,
re-identification, a bystander first, and the same through the openpose:DIR source."""

import numpy as np
import pytest

from planted.offline.eval_tracking import FPS, crossing, hips_x, person, write_openpose
from planted.nodes.openpose_source import OpenPoseSource
from planted.nodes.tracking import Performer, Tracker, plan_performer, plan_states
from planted.stream.messages import check_meta


def test_live_performer_through_a_crossing_in_full_view():
    """Both visible all the way, boxes overlapping for about 15 frames: no switch."""
    for seed in range(5):
        rng = np.random.default_rng(seed)
        seq = crossing(rng, occlude=(0, 0))
        perf = Performer(Tracker(FPS, image_wh=(1920, 1080)))
        got = [perf.step(people) for people in seq]
        assert {s for _, s, _ in got[1:]} == {"tracked"}, seed
        assert all(abs(hips_x(seq[f][k]) - (300 + 10 * f)) < 10 for f, (k, _, _) in enumerate(got)), seed


def test_live_performer_through_a_crossing_and_a_1s_occlusion():
    rng = np.random.default_rng(0)
    perf = Performer(Tracker(FPS, image_wh=(1920, 1080)))
    seq = crossing(rng)
    got = [perf.step(people) for people in seq]
    states = [s for _, s, _ in got]
    ids = {t for _, s, t in got}
    assert states[0] == "new" and ids == {got[0][2]}                  # one track id throughout
    assert states[45:75] == ["lost"] * 30                             # hidden: said, no person
    assert states[75] == "reacquired" and set(states[76:]) == {"tracked"}
    for f, (k, s, _) in enumerate(got):                               # never B: A's hips, x = 300 + 10 f
        if k is not None:
            assert abs(hips_x(seq[f][k]) - (300 + 10 * f)) < 10, f


def test_a_jump_beyond_human_speed_is_another_person():
    perf = Performer(Tracker(FPS))
    seq = [[person(500 + 5 * f, 400)] for f in range(10)] + [[person(1500, 400)] for _ in range(5)]
    got = [perf.step(p) for p in seq]
    assert [s for _, s, _ in got[9:12]] == ["tracked", "lost", "lost"]
    assert all(k is None for k, _, _ in got[10:])
    # after max_lost_s (1 s) the other person becomes a new performer with a new id
    perf2 = Performer(Tracker(FPS, max_lost_s=0.1))
    got2 = [perf2.step(p) for p in seq]
    assert got2[-1][1] == "tracked" and got2[-1][2] != got2[0][2]
    assert "new" in [s for _, s, _ in got2[10:]]


def test_person_option_picks_the_second_most_prominent():
    people = [person(960, 500), person(300, 300)]
    assert Performer(Tracker(FPS, image_wh=(1920, 1080))).step(people)[0] == 0
    assert Performer(Tracker(FPS, image_wh=(1920, 1080)), person=1).step(people)[0] == 1


def test_offline_plan_skips_a_bystander_alone_at_the_start():
    rng = np.random.default_rng(1)
    seq = [[person(150, 200, rng=rng)] + ([person(900 + 2 * f, 450, rng=rng)] if f >= 10 else [])
           for f in range(90)]
    tracker = Tracker(FPS, image_wh=(1920, 1080))
    ids = [tracker.update(p) for p in seq]
    totals = {t.id: t.prominence for t in tracker.tracks.values()}
    want = plan_performer(ids, totals)
    states = plan_states(ids, want)
    assert want[:10] == [-1] * 10 and states[:10] == ["none"] * 10
    assert states[10] == "new" and set(states[11:]) == {"tracked"}
    assert len(set(want[10:])) == 1 and want[10] == ids[10][1]



def test_openpose_source_crossing_with_occlusion(tmp_path):
    rng = np.random.default_rng(2)
    seq = crossing(rng)
    write_openpose(tmp_path, seq)
    src = OpenPoseSource(str(tmp_path), fps=FPS, layout="BODY_25", width=1920, height=1080, fast=True)
    fr = list(src.frames())
    states = [f.meta["tracking"] for f in fr]
    tracks = {f.meta["track"] for f in fr}
    assert len(tracks) == 1 and states[0] == "new"
    assert states[45:75] == ["lost"] * 30 and states[75] == "reacquired"
    for f in fr:
        assert check_meta(f.meta) is None
        kp = f["keypoints2d"]
        if f.meta["tracking"] == "lost":
            assert not kp[:, 2].any()                                 # no bystander, no frozen pose
        else:
            assert abs(hips_x(kp) - (300 + 10 * f.frame)) < 10
    assert src.counters["tracking_lost"] == 30 and src.tracks == 2


def test_openpose_source_first_frames_without_the_main_person(tmp_path):
    """A small bystander at the edge is alone for 15 frames; the performer then comes in and
    stays: the bystander must not be locked on to for the take."""
    rng = np.random.default_rng(3)
    seq = [[person(100, 250, rng=rng)] + ([person(800 + 3 * f, 500, rng=rng)] if f >= 15 else [])
           for f in range(100)]
    write_openpose(tmp_path, seq)
    fr = list(OpenPoseSource(str(tmp_path), fps=FPS, layout="BODY_25", fast=True).frames())
    assert [f.meta["tracking"] for f in fr[:15]] == ["none"] * 15
    assert all(not f["keypoints2d"][:, 2].any() for f in fr[:15])
    assert all(abs(hips_x(f["keypoints2d"]) - (800 + 3 * f.frame)) < 10 for f in fr[15:])
    # person=1 takes the bystander instead, while they are there
    fr1 = list(OpenPoseSource(str(tmp_path), fps=FPS, layout="BODY_25", fast=True, person=1).frames())
    assert abs(hips_x(fr1[0]["keypoints2d"]) - 100) < 10 and fr1[0].meta["tracking"] == "new"


def test_tracking_meta_is_validated():
    assert check_meta({"tracking": "lost", "track": 3}) is None
    assert "tracking" in check_meta({"tracking": "gone"})
    assert "track" in check_meta({"track": "3"})


@pytest.mark.parametrize("max_speed", [0.0, -1.0])
def test_openpose_rejects_bad_tracking_options(tmp_path, max_speed):
    from planted.stream.errors import ConfigError
    with pytest.raises(ConfigError, match="max_speed"):
        OpenPoseSource(str(tmp_path), max_speed=max_speed)


def test_recon_starts_over_at_a_new_performer():
    """A declared performer change (a new track id) restarts the reconstruction's window, so
    the new person is not pulled towards the last one's carried pose."""
    from planted.nodes.recon import ReconNode
    from planted.stream.messages import Camera, Frame
    cam = Camera.from_fov(1920, 1080, 60)
    node = ReconNode()
    out = []
    for f in range(24):
        kp = person(600 if f < 12 else 1400, 450, 900)
        fr = Frame(frame=f, t_ns=round(f * 1e9 / FPS), source="test", camera=cam, arrays={"keypoints2d": kp},
                   meta={"tracking": "tracked", "track": 0 if f < 12 else 1})
        out += node.process(fr)
    out += node.flush()
    win = {g.frame: g.meta["recon"]["window"] for g in out}
    assert win[11] > 1 and win[12] == 1


def test_tracking_meta_travels_through_jsonl_and_mcap(tmp_path):
    from planted.nodes.jsonl_io import JsonlSink, JsonlSource
    from planted.nodes.mcap_io import McapSink, McapSource
    rng = np.random.default_rng(4)
    d = tmp_path / "op"
    d.mkdir()
    write_openpose(d, crossing(rng, frames=80))
    fr = list(OpenPoseSource(str(d), fps=FPS, layout="BODY_25", fast=True).frames())
    want = [(f.meta["tracking"], f.meta["track"]) for f in fr]
    for sink, source, name in ((JsonlSink, JsonlSource, "t.jsonl"), (McapSink, McapSource, "t.mcap")):
        s = sink(str(tmp_path / name))
        s.setup()
        for f in fr:
            s.write(f)
        s.teardown()
        back = list(source(str(tmp_path / name), fast=True).frames())
        assert [(g.meta["tracking"], g.meta["track"]) for g in back] == want, name


def test_cli_person_flag_sets_the_source_option():
    import argparse
    from planted.cli import run as cmd_run
    p = argparse.ArgumentParser()
    cmd_run.configure(p)
    g = cmd_run.build(p.parse_args(["--source", "video:take.mp4", "--sink", "jsonl:a.jsonl", "--person", "2"]))
    assert g.nodes["source"].params["person"] == 2


def test_preview_hud_shows_the_tracking_state():
    from planted.render.overlay import SEP, overlay_lines
    from planted.stream.messages import Frame
    lines = overlay_lines(Frame(frame=1, t_ns=0, meta={"tracking": "lost", "track": 3}), {})
    assert f"tracking lost{SEP}track 3" in lines
    assert not any(ln.startswith("tracking") for ln in overlay_lines(Frame(frame=1, t_ns=0), {}))


def test_offline_plan_hands_over_when_the_performer_leaves_for_good():
    """A (the most prominent over the take) is there for 70 frames and leaves; B comes in at 110
    (after A's track ended) and stays: A's frames, then "lost" (no person), then B as a new
    performer with a new id."""
    seq = [([person(500 + 2 * f, 450)] if f < 70 else []) + ([person(1200, 400)] if f >= 110 else [])
           for f in range(150)]
    tracker = Tracker(FPS)
    ids = [tracker.update(p) for p in seq]
    totals = {t.id: t.prominence for t in [*tracker.tracks.values(), *tracker.ended]}
    want = plan_performer(ids, totals)
    states = plan_states(ids, want)
    assert states[0] == "new" and set(states[1:70]) == {"tracked"} and set(states[70:110]) == {"lost"}
    assert states[110] == "new" and set(states[111:]) == {"tracked"}
    assert want[0] != want[110] and set(want[110:]) == {want[110]}
