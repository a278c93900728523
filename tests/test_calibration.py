"""Camera calibration files (stream/calibration.py) and `--camera` wiring (cli/run.py)."""
import argparse

import cv2
import numpy as np
import pytest

from planted.stream import calibration as C
from planted.stream.errors import CalibrationError, ConfigError

K = np.array([[1500.0, 0, 530.0], [0, 1490.0, 950.0], [0, 0, 1]])
DIST = np.array([-0.05, 0.14, 0.0006, 0.0007, 0.0])
RVEC = np.array([1.9, 0.3, -0.2])
T_M = np.array([0.2, 1.1, 4.0])
R = cv2.Rodrigues(RVEC.reshape(3, 1))[0]


def _check(cal, dist=True, extr=True):
    c = cal.camera
    assert (c.width, c.height) == (1088, 1920)
    assert (c.fx, c.fy, c.cx, c.cy) == pytest.approx((1500, 1490, 530, 950), abs=1e-6)
    if dist:
        assert cal.dist == pytest.approx(DIST, abs=1e-9)
    if extr:
        assert cal.R == pytest.approx(R, abs=1e-6) and cal.t_m == pytest.approx(T_M, abs=1e-6)


def test_our_toml(tmp_path):
    p = tmp_path / "cam.toml"
    p.write_text(f"""[camera]
width = 1088
height = 1920
fx = 1500.0
fy = 1490.0
cx = 530.0
cy = 950.0
dist = {DIST.tolist()}
rotation = {RVEC.tolist()}
translation_m = {T_M.tolist()}
camera_height_m = 1.5
camera_pitch_deg = 12.0
camera_roll_deg = -3.0
""")
    cal = C.load(p)
    _check(cal)
    assert (cal.height_m, cal.pitch_deg, cal.roll_deg) == (1.5, 12.0, -3.0)


def test_pose2sim_toml_picks_a_camera_by_name_or_index(tmp_path):
    p = tmp_path / "Calib.toml"
    body = []
    for n in ("cam_01", "cam_02"):
        body.append(f"""[{n}]
name = "{n}"
size = [1088.0, 1920.0]
matrix = {K.tolist()}
distortions = {DIST[:4].tolist()}
rotation = {RVEC.tolist()}
translation = {T_M.tolist()}
fisheye = false
""")
    p.write_text("\n".join(body) + "\n[metadata]\nadjusted = false\nerror = 0.0\n")
    _check(C.load(f"{p}:cam2"))
    assert C.load(f"{p}:cam_02").name == C.load(f"{p}:2").name == "cam_02"
    with pytest.raises(CalibrationError, match="2 cameras"):
        C.load(p)
    with pytest.raises(CalibrationError, match="no camera 'cam9'"):
        C.load(f"{p}:cam9")


@pytest.mark.parametrize("suffix", ["yaml", "xml"])
def test_opencv_filestorage(tmp_path, suffix):
    p = tmp_path / f"cam.{suffix}"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1088)
    fs.write("image_height", 1920)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", DIST.reshape(1, 5))
    fs.write("rotation", R)
    fs.write("translation_m", T_M.reshape(3, 1))
    fs.release()
    _check(C.load(p))


def test_qualisys_qca_units_and_axes(tmp_path):
    # The .qca way: 1/64 px, principal point before the fov_video shift, centre in mm,
    # M = diag(1, -1, -1) R (Qualisys camera axes), as the data README describes.
    left, top = 8, 0
    M = np.diag([1.0, -1.0, -1.0]) @ R
    c_mm = (-R.T @ T_M) * 1000
    rs = " ".join(f'r{i + 1}{j + 1}="{float(M[i, j])!r}"' for i in range(3) for j in range(3))
    p = tmp_path / "Calib.qca.txt"
    p.write_text(f"""<?xml version='1.0' encoding='ASCII'?>
<calibration type="regular"><cameras>
<camera active="1" serial="cam_01" viewrotation="0">
<fov_video bottom="1919" left="{left}" right="{left + 1087}" top="{top}"/>
<transform {rs} x="{float(c_mm[0])!r}" y="{float(c_mm[1])!r}" z="{float(c_mm[2])!r}"/>
<intrinsic centerPointU="{(530 + left) * 64}" centerPointV="{950 * 64}" focalLengthU="{1500 * 64}"
 focalLengthV="{1490 * 64}" radialDistortion1="-0.05" radialDistortion2="0.14" radialDistortion3="0"
 tangentalDistortion1="0.0006" tangentalDistortion2="0.0007"/>
</camera></cameras></calibration>""")
    _check(C.load(p))


def test_floor_pose_scaling_projection_and_errors(tmp_path):
    # A camera 2 m above z = 0 (Z up), looking horizontally along +Y, then tilted down 30 deg.
    th = np.radians(30)
    look = np.array([0, np.cos(th), -np.sin(th)])
    x = np.array([1.0, 0, 0])
    y = np.cross(look, x)                         # image down
    Rw = np.stack([x, y, look])
    cal = C._make("c", 1280, 720, [[1000, 0, 640], [0, 1000, 360], [0, 0, 1]], None, Rw, -Rw @ [0, 0, 2.0])
    h, pitch = cal.floor_pose(0.1)
    assert (h, pitch) == pytest.approx((1.9, 30.0))
    p = np.array([0.3, 4.0, 0.5])
    uv = cal.project(p)
    q = Rw @ p + cal.t_m
    assert uv == pytest.approx([1000 * q[0] / q[2] + 640, 1000 * q[1] / q[2] + 360])
    half = cal.for_image(640, 360).camera                 # same aspect: scaled
    assert (half.fx, half.cx) == pytest.approx((500, 320))
    crop = cal.for_image(1272, 720).camera                # one side equal: a crop, unchanged
    assert (crop.fx, crop.cx, crop.width) == (1000, 640, 1272)
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nwidth = 640\n")
    with pytest.raises(CalibrationError, match="bad.toml"):
        C.load(bad)
    with pytest.raises(CalibrationError, match="no such file"):
        C.load(tmp_path / "none.yaml")


def test_the_take_calibration_reads_and_reprojects():
    from planted.offline.real_take import TAKE_DIR
    from tests.conftest import need
    path = need(TAKE_DIR / "Calib.qca.txt")
    cams = C.read_all(path)
    assert [c.name for c in cams] == ["cam_01", "cam_02", "cam_03", "cam_04"]
    h, pitch = cams[0].floor_pose(0.0)
    assert 1.8 < h < 2.0 and 15 < pitch < 30              # mounted high, looking down at the deck


def test_a_rolled_camera_gives_its_floor_exactly():
    """The take's cameras are rolled (cam04 by 26 degrees): height, pitch and roll as ReconNode
    options give the floor plane the extrinsics give (roll 0 put cam04's floor off by
    tan(26 deg) x the sideways distance), and the floor estimate reports that roll."""
    from planted.nodes._floor import FloorEstimate, plane_from_pitch
    from planted.offline.real_take import TAKE_DIR
    from tests.conftest import need
    cams = C.read_all(need(TAKE_DIR / "Calib.qca.txt"))
    rolls = [c.roll_deg_from_extrinsics() for c in cams]
    assert abs(rolls[3]) > 20 and abs(rolls[0]) > 10, rolls
    for c, roll in zip(cams, rolls):
        h, pitch = c.floor_pose(0.08)
        n, d = plane_from_pitch(h, pitch, roll)
        assert np.allclose(n, c.R @ c.up, atol=1e-9) and d == pytest.approx(h)
        p_floor = c.centre_m - h * c.up + np.array([0.7, -0.4, 0.0])     # a point on the floor, off the axis
        assert (c.R @ p_floor + c.t_m) @ n + d == pytest.approx(0.0, abs=1e-9)
        info = FloorEstimate(h, pitch, camera_roll_deg=roll).info()
        assert info["roll_deg"] == pytest.approx(roll, abs=0.01) and info["pitch_deg"] == pytest.approx(pitch, abs=0.01)


def _run_args(*argv):
    from planted.cli import run as R_
    p = argparse.ArgumentParser()
    R_.configure(p)
    return R_.build(p.parse_args(list(argv)))


def test_camera_flag_reaches_recon_and_the_pose_source(tmp_path):
    p = tmp_path / "cam.toml"
    p.write_text(f"[camera]\nwidth = 1088\nheight = 1920\nK = {K.tolist()}\nrotation = {RVEC.tolist()}\n"
                 f"translation_m = {T_M.tolist()}\n")
    d = tmp_path / "json"
    d.mkdir()
    g = _run_args("--source", f"openpose:{d}", "--sink", "jsonl:x.jsonl", "--camera", str(p))
    assert g.nodes["recon"].params == {"calibration": str(p)}
    assert "calib" not in g.nodes["source"].params
    g = _run_args("--source", f"video:{p}", "--sink", "jsonl:x.jsonl", "--camera", str(p), "--camera-floor", "0.08")
    assert g.nodes["source"].params["calib"] == str(p)
    h, pitch = C.load(p).floor_pose(0.08)
    assert g.nodes["recon"].params["camera_height_m"] == pytest.approx(h)
    assert g.nodes["recon"].params["camera_pitch_deg"] == pytest.approx(pitch)
    assert g.nodes["recon"].params["camera_roll_deg"] == pytest.approx(C.load(p).roll_deg_from_extrinsics())
    with pytest.raises(ConfigError, match="needs --camera"):
        _run_args("--source", f"openpose:{d}", "--sink", "jsonl:x.jsonl", "--camera-floor")


def test_recon_uses_the_calibration_and_undistorts(tmp_path):
    from planted.nodes.recon import ReconNode
    from planted.stream.messages import Camera, Frame
    p = tmp_path / "cam.toml"
    p.write_text(f"[camera]\nwidth = 1088\nheight = 1920\nK = {K.tolist()}\ndist = {DIST.tolist()}\n")
    node = ReconNode(calibration=str(p))
    kp = np.zeros((25, 3), np.float32)
    kp[:, 0], kp[:, 1], kp[:, 2] = np.linspace(100, 900, 25), np.linspace(200, 1700, 25), 0.9
    f = Frame(frame=0, t_ns=0, camera=Camera.from_fov(1088, 1920, 60.0), arrays={"keypoints2d": kp})
    out = node.process(f)
    assert out[0].meta["recon"]["intrinsics"] == "calibration"
    assert node._camera(f)[0] == pytest.approx((1500, 1490, 530, 950))
    uv = node.rows[-1].uv[:25]                                # its BODY_25 rows (then the torso joints)
    assert np.abs(uv - kp[:, :2]).max() > 1.0                 # the distortion was taken out
    assert uv == pytest.approx(C.load(p).undistort_px(kp[:, :2]), abs=1e-6)


def test_camera_flag_on_a_graph_file(tmp_path):
    p = tmp_path / "cam.toml"
    p.write_text(f"[camera]\nwidth = 640\nheight = 480\nK = {K.tolist()}\ncamera_height_m = 1.4\n")
    g = tmp_path / "g.toml"
    g.write_text(f"""[nodes.source]
class = "planted.nodes.openpose_source:OpenPoseSource"
spec = "{tmp_path}"
[nodes.contacts]
class = "planted.nodes.contacts:ContactNode"
inputs = ["source"]
[nodes.recon]
class = "planted.nodes.recon:ReconNode"
inputs = ["contacts"]
[nodes.out]
class = "planted.nodes.jsonl_io:JsonlSink"
inputs = ["recon"]
spec = "x.jsonl"
""")
    graph = _run_args(str(g), "--camera", str(p))
    assert graph.nodes["recon"].params == {"calibration": str(p), "camera_height_m": 1.4}
    g.write_text(g.read_text().replace("[nodes.recon]", "[nodes.fit]").replace('["recon"]', '["fit"]'))
    with pytest.raises(ConfigError, match="no node named recon"):
        _run_args(str(g), "--camera", str(p))
