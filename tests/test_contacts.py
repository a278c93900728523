import logging

import numpy as np
import pytest

from planted.offline import mocap
from planted.kinematics.contact_input import CONTACT_IDX, window_features
from planted.nodes.contacts import MODELS, ContactNode, Hysteresis
from planted.stream.messages import Frame
from planted.stream.paths import OPENPOSE_POSE2SIM
from tests.conftest import need, requires

CAUSAL, CENTRED = MODELS / "contact_causal.onnx", MODELS / "contact_centred.onnx"
needs_data = requires(mocap.MOCAP_ROOT / "bandai" / "index.csv")




@pytest.fixture(scope="module")
def take():
    """A test-split walking clip through a virtual camera, detector noise and clean-up."""
    need(mocap.MOCAP_ROOT / "bandai" / "index.csv")
    from planted.offline import synth
    clips = {c.key: c for c in mocap.clip_index()}
    test = [c for c in mocap.split_clips(list(clips.values()))["test"] if c.content == "walk"]
    t = synth.make_take(mocap.load_clip(test[0]), np.random.default_rng(3))
    t.kp2d = synth.clean_takes([t.kp2d], [t.t_ns])[0]
    return t


def frames_of(t, n=None):
    n = n or len(t.kp2d)
    return [Frame(frame=i, t_ns=int(t.t_ns[i]), source="test", arrays={"keypoints2d": t.kp2d[i]}) for i in range(n)]


def test_window_features_invariant_to_translation_and_scale():
    rng = np.random.default_rng(0)
    win = np.concatenate([rng.uniform(100, 500, (7, 25, 2)), rng.uniform(0.2, 1, (7, 25, 1))], -1)
    a = window_features(win)
    moved = win.copy()
    moved[..., :2] = moved[..., :2] * 2.5 + [300, -40]
    assert np.allclose(window_features(moved), a, atol=1e-5)
    gap = win.copy()
    gap[3, CONTACT_IDX[8]] = 0                                   # a missing left big toe
    f = window_features(gap, use_conf=True)
    assert f.shape == (7, 10, 3) and (f[3, 8] == 0).all()
    assert np.isfinite(window_features(np.zeros((7, 25, 3)))).all()   # nothing present: zeros, no NaN


def test_hysteresis_thresholds_and_min_duration():
    h = Hysteresis(on=0.6, off=0.4, min_frames=3, n=1)
    seq = [0.5, 0.7, 0.3, 0.3, 0.3, 0.5, 0.45, 0.35, 0.7]
    got = [bool(h(np.array([p]))[0]) for p in seq]
    #      0.5 stays off; 0.7 on; held 3 frames despite 0.3; then off; 0.5/0.45 hold off...
    assert got == [False, True, True, True, False, False, False, False, True]
    h = Hysteresis()
    assert sum(h(p).sum() for p in np.full((5, 4), 0.5)) == 0          # between off and on: never on


@needs_data
def test_causal_node_on_walk(take):
    node = ContactNode(model=str(need(CAUSAL)))
    node.setup()
    out = [node.process(f) for f in frames_of(take)]
    assert all(len(o) == 1 for o in out)
    out = [o[0] for o in out]
    T = node.T
    assert [f.meta["contacts_warmup"] for f in out[:T]] == [True] * (T - 1) + [False]
    c, s = out[20]["contacts"], out[20]["contact_state"]
    assert c.dtype == np.float32 and c.shape == (4,) and s.dtype == bool and s.shape == (4,)
    p = np.stack([f["contacts"] for f in out])
    st = np.stack([f["contact_state"] for f in out])
    ok = take.visible[:, [19, 21, 22, 24]]
    acc = ((p > 0.5) == take.contacts)[ok].mean()
    assert acc > 0.85, acc
    assert ((st == take.contacts)[ok]).mean() > 0.85
    # hysteresis flickers no more than thresholding at 0.5
    assert np.abs(np.diff(st.astype(int), axis=0)).sum() <= np.abs(np.diff((p > 0.5).astype(int), axis=0)).sum()


@needs_data
def test_gaps_lost_frames_and_bad_input_never_crash(take, caplog):
    node = ContactNode(model=str(need(CAUSAL)))
    node.setup()
    fr = frames_of(take, 60)
    for f in fr[:20]:
        node.process(f)
    blank = fr[20].copy()
    blank.arrays["keypoints2d"] = np.zeros((25, 3), np.float32)
    for i in range(20, 30):                                       # ten frames with nothing detected
        g = blank.copy(frame=i, t_ns=fr[i].t_ns)
        o = node.process(g)[0]
        assert np.isfinite(o["contacts"]).all()
    assert np.allclose(o["contacts"], 0.5, atol=0.05)             # no evidence: undecided
    assert o.meta["contacts_quality"] < 0.35
    o = node.process(fr[40])[0]                                   # frames 30-39 lost in transport
    assert o.meta["contacts_warmup"] is False and o["contacts"].shape == (4,)
    with caplog.at_level(logging.WARNING, logger="planted"):
        bad = fr[41].copy()
        bad.arrays["keypoints2d"] = np.zeros((3, 3), np.float32)
        assert len(node.process(bad)) == 1
        nokp = fr[42].copy()
        nokp.arrays = {}
        assert len(node.process(nokp)) == 1
    assert node.counters["rejected"] == 2 and "keypoints2d" in caplog.text
    late = fr[43].copy(t_ns=fr[43].t_ns + 2_000_000_000)            # a 2 s jump restarts the window
    assert node.process(late)[0].meta["contacts_warmup"] is True


@needs_data
def test_centred_node_lags_and_flushes_tail(take):
    node = ContactNode(variant="centred", model=str(need(CENTRED)))
    node.setup()
    T, lag = node.T, node.T // 2
    fr = frames_of(take, 80)
    out = []
    for i, f in enumerate(fr):
        got = node.process(f)
        assert len(got) == (1 if i >= lag else 0)
        out += got
    tail = node.flush()
    assert len(tail) == lag and all(f.meta["contacts_tail"] for f in tail)
    out += tail
    assert [f.frame for f in out] == list(range(80))
    assert out[10].meta["lag_frames"] == lag
    # frame 30's probabilities are the model on the window centred on frame 30
    from planted.nodes.contacts import open_session
    sess = open_session(CENTRED)
    win = np.stack([f["keypoints2d"] for f in fr[30 - lag:30 + lag + 1]])
    p = sess.run(None, {"keypoints": window_features(win)[None]})[0][0]
    assert np.allclose(out[30]["contacts"], p, atol=1e-5)


def test_model_files_small_with_metadata():
    import onnx
    for p, var in ((CAUSAL, "causal"), (CENTRED, "centred")):
        need(p)
        assert p.stat().st_size <= 10 * 1024 * 1024
        meta = {x.key: x.value for x in onnx.load(str(p)).metadata_props}
        assert meta["variant"] == var and int(meta["window_frames"]) == 7
        assert int(meta["lookahead_frames"]) == (0 if var == "causal" else 3)
        assert "CC BY-NC" in meta["licence"]


def test_missing_model_is_a_clear_error(tmp_path):
    from planted.stream.errors import ConfigError
    with pytest.raises(ConfigError, match="contact model not found"):
        ContactNode(model=str(tmp_path / "nope.onnx")).setup()
    with pytest.raises(ValueError, match="variant"):
        ContactNode(variant="sideways")


@needs_data
def test_eval_quick_via_cli(capsys):
    need(CAUSAL)
    from planted.cli.main import main
    assert main(["eval", "contacts", "--quick", "--no-fig4"]) == 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "velocity heuristic" in out and "TCN causal (T=7)" in out
    row = next(line for line in out.splitlines() if line.startswith("| TCN causal (T=7)"))
    maps = [float(x) for x in row.strip("|").split("|")[1:]]
    assert 0.5 < maps[4] <= 1.0 and 0.5 < maps[9] <= 1.0


OPENPOSE = OPENPOSE_POSE2SIM


@requires(OPENPOSE)
def test_cli_run_openpose_to_jsonl_writes_contacts(tmp_path):
    """openpose source -> clean-up -> contacts -> jsonl sink through `planted run` (direct mode;
    the standard graph adds recon, which other tests cover)."""
    import json
    need(CAUSAL)
    from planted.cli.main import main
    out = tmp_path / "out.jsonl"
    graph = tmp_path / "g.toml"
    graph.write_text(f'''
[runtime]
mode = "direct"
flow = "fast"
[nodes.source]
class = "planted.nodes.openpose_source:OpenPoseSource"
spec = "{OPENPOSE.resolve()}"
params = {{ fps = 60.0 }}
[nodes.cleanup]
class = "planted.nodes.cleanup:CleanupNode"
inputs = ["source"]
[nodes.contacts]
class = "planted.nodes.contacts:ContactNode"
inputs = ["cleanup"]
[nodes.jsonl]
class = "planted.nodes.jsonl_io:JsonlSink"
spec = "{out}"
inputs = ["contacts"]
''')
    assert main(["run", str(graph)]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()[1:]]
    assert len(lines) == 100
    for d in lines:
        assert set(d["contacts"]) == {"left_toe", "left_heel", "right_toe", "right_heel"}
        assert all(0 <= v <= 1 for v in d["contacts"].values())
        assert all(isinstance(v, bool) for v in d["contact_state"].values())
    states = np.array([[d["contact_state"][k] for k in ("left_toe", "left_heel", "right_toe", "right_heel")] for d in lines])
    assert 0.2 < states.mean() < 0.95          # a person balancing and stepping: mostly planted, not always


@needs_data
@pytest.mark.parametrize("variant, path", [("causal", CAUSAL), ("centred", CENTRED)])
def test_stride_at_60_fps_spans_the_training_time(take, variant, path):
    """At 60 fps the window takes every second frame, so it spans what 7 frames at 30 fps do."""
    from planted.nodes.contacts import open_session
    need(path)
    node = ContactNode(variant=variant, model=str(path))
    node.setup()
    fr = [f.copy(t_ns=i * 16_666_667) for i, f in enumerate(frames_of(take, 60))]
    out = [g for f in fr for g in node.process(f)] + node.flush()
    assert node.stride == 2 and [g.frame for g in out] == list(range(60))
    lag = 0 if variant == "causal" else 6
    assert out[30].meta.get("lag_frames", 0) == lag and out[30].meta["contacts_stride"] == 2
    lab = node.label_row
    rows = [fr[30 + (i - lab) * 2]["keypoints2d"] for i in range(7)]
    p = open_session(path).run(None, {"keypoints": window_features(np.stack(rows))[None]})[0][0]
    assert np.allclose(out[30]["contacts"], p, atol=1e-5)
    assert [g.meta["contacts_warmup"] for g in out[:14]] == [True] * (12 - lag) + [False] * (2 + lag)


@needs_data
def test_dash_contacts_recall_on_a_short_clip():
    """The shipped causal model on the test split's dash (one virtual camera, the evaluation's
    detector noise and clean-up, 99 frames at 30 fps; 2-3-frame stances, the runner 5-10 m
    away): most of the stance frames are found (recall 0.82, precision 0.77, AP 0.85 when
    written; every type: `planted eval contacts --by-type`, docs/contacts.md)."""
    from planted.offline import contact_types, synth
    from planted.offline import eval_recon as E
    from planted.stream.layout import FOOT_POINT_INDEX
    clip = next(c for c in synth.split_lists()["test"] if c.content == "dash")
    obs = E.make_obs(clip, 0, 150)
    clean = E.run_cleanup(obs)[:2]
    states, p = E.run_contacts(obs, *clean, "causal")
    s = contact_types.scores(obs.contacts, states, p, obs.take.visible[:, FOOT_POINT_INDEX])
    assert s["frames"] > 50, s
    assert s["recall"] > 0.7 and s["precision"] > 0.6 and s["ap"] > 0.75, s
