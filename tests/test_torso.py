"""The body model's torso (Spine, Chest between MidHip and Neck): a bent spine is reconstructed
bent, not as the rigid trunk's compromise; the torso's lengths come from the measured trunk."""
import numpy as np

from planted.kinematics import quat, skeleton as sk
from planted.nodes._shape import Lengths
from planted.nodes.recon import ReconNode
from planted.stream.layout import INDEX
from planted.stream.messages import Camera, Frame

CAM = Camera.from_fov(1280, 720, 60.0)
X, Y, Z = np.eye(3)


def _bent_take(n=45, seed=0):
    """A person standing 3.5 m from the camera, the torso bent sideways (0.2 rad at Spine and
    at Chest) and forwards (0.15 rad at Chest), swaying slowly; exact 2D + 2 px and root-relative
    3D + 1 cm noise. Returns (camera-frame joints (n, J, 3), frames)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    lrot = np.tile(quat.identity((sk.J,)), (n, 1, 1))
    sway = 0.05 * np.sin(2 * np.pi * t / 1.5)
    lrot[:, sk.SPINE] = quat.from_axis_angle(Z, 0.2 + sway)
    lrot[:, sk.CHEST] = quat.mul(quat.from_axis_angle(Z, np.full(n, 0.2)), quat.from_axis_angle(X, np.full(n, 0.15)))
    for s, sign in (("L", 1), ("R", -1)):                    # arms down
        lrot[:, sk.INDEX[s + "Shoulder"]] = quat.from_axis_angle(Z, np.full(n, -sign * 1.2))
    world = sk.fk(quat.normalize(lrot), np.c_[np.zeros(n), np.full(n, 0.93), np.zeros(n)], sk.DEFAULT_LENGTHS_M)
    cam = world * [1.0, -1.0, -1.0] + [0.0, 1.2, 3.5]        # facing the camera, camera 1.2 m up
    frames = []
    for i in range(n):
        p = cam[i, :25]
        uv = np.c_[p[:, 0] / p[:, 2] * CAM.fx + CAM.cx, p[:, 1] / p[:, 2] * CAM.fy + CAM.cy] + rng.normal(0, 2.0, (25, 2))
        kp2 = np.c_[uv, np.full(25, 0.9)].astype(np.float32)
        kp3 = (p + rng.normal(0, 0.01, (25, 3))).astype(np.float32)
        frames.append(Frame(frame=i, t_ns=int(t[i] * 1e9), source="test", camera=CAM,
                            arrays={"keypoints2d": kp2, "keypoints3d": kp3,
                                    "contact_state": np.ones(4, bool)}))
    return cam, frames


def _reconstruct(frames, **params):
    node = ReconNode(**params)
    out = []
    for f in frames:
        out += node.process(f)
    out += node.flush()
    return np.array([node.floor.to_camera(g["joints"].astype(np.float64)) for g in out]), out


def _axis_tilt_deg(p):
    """(n, J, 3) -> (n,) angle between the hip axis and the shoulder axis (lateral bend)."""
    u = p[:, INDEX["LHip"]] - p[:, INDEX["RHip"]]
    v = p[:, INDEX["LShoulder"]] - p[:, INDEX["RShoulder"]]
    c = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_a_bent_spine_is_reconstructed_bent():
    truth, frames = _bent_take()
    bent, out = _reconstruct(frames)
    stiff, _ = _reconstruct(frames, sigma_bend=1e-3)         # a torso that cannot bend: the rigid trunk
    late = slice(15, None)

    def rel_err(p):                                          # root-relative (depth is monocular)
        return np.linalg.norm((p - p[:, sk.ROOT:sk.ROOT + 1])[late, :25]
                              - (truth - truth[:, sk.ROOT:sk.ROOT + 1])[late, :25], axis=-1)
    err, err_stiff = rel_err(bent), rel_err(stiff)
    upper = [INDEX[n] for n in ("Neck", "RShoulder", "LShoulder", "Nose")]
    # The shoulders and neck follow the bend; a rigid trunk leaves them centimetres off
    # (measured: 1.7 against 3.0 cm; all joints 1.9 against 5.7 cm on the torso branch alone,
    # 1.8 against 2.9 and 1.9 against 3.7 cm once the root tie and lock onset of the other
    # issue-10 work merged).
    assert err[:, upper].mean() < 0.025 and err[:, upper].mean() < 0.7 * err_stiff[:, upper].mean()
    assert err.mean() < 0.7 * err_stiff.mean()
    tilt, tilt_true, tilt_stiff = (_axis_tilt_deg(p[late]) for p in (bent, truth, stiff))
    assert tilt_true.mean() > 20
    # measured: 17.9 degrees of the true 21.9 (sigma_bend 0.2 rad; 0.1: 12.9, 0.3: 20.0), stiff 10.1
    assert tilt.mean() > 0.75 * tilt_true.mean() and tilt_stiff.mean() < 0.5 * tilt_true.mean()
    # The emitted rotations bend at Spine and at Chest, and reproduce the joints by FK.
    g = out[-1]
    q = g["rotations"].astype(np.float64)
    assert all(1 - abs(q[j, 0]) > 1e-3 for j in sk.TORSO)
    p = sk.fk(q, g["root"][:3].astype(np.float64), g["bone_lengths"].astype(np.float64))
    assert np.abs(p - g["joints"]).max() < 1e-3


def test_torso_lengths_split_the_measured_trunk():
    """From 3D keypoints of a body with a 0.55 m trunk and 0.2 m shoulders, the torso's
    segments sum to the trunk (split by TORSO_FRACTIONS), the shoulders sit 0.2 m beside
    the Neck, and the rest pose reproduces both distances."""
    L = sk.DEFAULT_LENGTHS_M.copy()
    L[[sk.SPINE, sk.CHEST, INDEX["Neck"]]] = 0.55 * sk.TORSO_FRACTIONS
    L[sk.SHOULDERS] = np.hypot(0.2, L[INDEX["Neck"]])
    rest = sk.rest_pose(L)
    rng = np.random.default_rng(1)
    est = Lengths(shape_s=1.0, refine_s=2.0)
    for i in range(40):
        kp = rest + rng.normal(0, 0.005, rest.shape)
        mask = np.r_[np.ones(25, bool), np.zeros(sk.J - 25, bool)]
        est.update(kp[:25], mask[:25], int(i * 33e6))
    v = est.value
    assert abs(v[[sk.SPINE, sk.CHEST, INDEX["Neck"]]].sum() - 0.55) < 0.01
    assert np.allclose(v[[sk.SPINE, sk.CHEST, INDEX["Neck"]]] / v[[sk.SPINE, sk.CHEST, INDEX["Neck"]]].sum(),
                       sk.TORSO_FRACTIONS, atol=1e-6)
    p = sk.rest_pose(v)
    assert abs(np.linalg.norm(p[INDEX["Neck"]] - p[sk.ROOT]) - 0.55) < 0.01
    assert abs(np.linalg.norm(p[INDEX["LShoulder"]] - p[INDEX["Neck"]]) - 0.2) < 0.01


def test_parts_bench_runs(capsys):
    """bench/recon_parts.py (what the torso costs, docs/recon.md) still runs against the solver."""
    import runpy
    from pathlib import Path
    mod = runpy.run_path(str(Path(__file__).resolve().parents[1] / "bench" / "recon_parts.py"))
    assert mod["main"](["--frames", "4", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert "torso bending term" in out and "band 150" in out
