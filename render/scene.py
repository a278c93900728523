"""The preview scene in moderngl, rendered offscreen (EGL, headless; llvmpipe is fine).

Draws a floor grid at y = 0, the skeleton as shaded cylinders (bones) and spheres
(joints), the four foot points as unlit spheres (green in contact, red not, grey when the
frame has no contact state) and a short trail per foot point, so a sliding foot shows as
a streak while a planted one stays a dot. `render()` returns the image as (H, W, 3) uint8
BGR, top row first, ready for OpenCV (the shaders write BGR and the projection is flipped
in y, so the read-back needs no copy or flip).
"""
from __future__ import annotations

import collections
from pathlib import Path

import numpy as np

from planted.stream.layout import FOOT_POINT_INDEX

from .camera import OrbitCamera
from .pose import NAMES, PoseView, bone_segments, joint_sides

HERE = Path(__file__).resolve().parent
GREEN, RED, GREY = (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.6, 0.6, 0.6)
SIDE_RGB = np.array([(0.80, 0.80, 0.80), (0.30, 0.55, 1.00), (1.00, 0.55, 0.20)])
# --people N: one colour per track (id modulo 6), its left side a shade lighter than its right
TRACK_RGB = np.array([(0.95, 0.85, 0.25), (0.35, 0.85, 0.95), (0.95, 0.40, 0.75),
                      (0.55, 0.95, 0.45), (0.70, 0.55, 1.00), (1.00, 0.60, 0.35)])


def track_rgb(track: int) -> np.ndarray:
    """(3, 3) side colours (centre, left, right) of a track: its colour, lighter on the left."""
    c = TRACK_RGB[int(track) % len(TRACK_RGB)]
    return np.stack([c, 0.6 * c + 0.4, 0.8 * c])
BACKGROUND = (0.11, 0.12, 0.14)
# Tessellation: llvmpipe's cost per image follows the triangle count more than the pixels
# (960x540: the empty scene 1.6 ms of CPU, the person and the trails' 176 segments 4.5 ms
# more), so the trails, a few pixels across, are 4-sided prisms, and the spheres 8 x 12.
SPHERE_RINGS, SPHERE_SEGMENTS, CYLINDER_SEGMENTS, TRAIL_SEGMENTS = 8, 12, 12, 4
MAX_CYLINDERS = 1024
MAX_SPHERES = 128
BONE_RADIUS_M, JOINT_RADIUS_M, MARKER_RADIUS_M, TRAIL_RADIUS_M = 0.02, 0.028, 0.04, 0.008
FLIP_Y = np.diag([1.0, -1.0, 1.0, 1.0])    # GL reads bottom-up; flipping clip y makes row 0 the top
_NOT_FOOT = np.ones(len(NAMES), bool)       # (P,) joints drawn as plain spheres (foot points get markers)
_NOT_FOOT[FOOT_POINT_INDEX] = False


GL_PACK_ALIGNMENT, GL_RGB, GL_UNSIGNED_BYTE = 0x0D05, 0x1907, 0x1401


def _gl_without_gil():
    """libGL's glFinish / glReadPixels / glPixelStorei through ctypes, which lets go of the GIL
    for the call (moderngl never does): llvmpipe's rasterising (the wait in glFinish) and the
    read-back then leave the process's other threads (the node thread taking frames, the web
    server) free to run. None where libGL cannot be loaded: moderngl's read_into then."""
    import ctypes
    import ctypes.util
    try:
        gl = ctypes.CDLL(ctypes.util.find_library("GL") or "libGL.so.1")
        fns = gl.glFinish, gl.glReadPixels, gl.glPixelStorei
    except (OSError, AttributeError):
        return None
    fns[1].argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_uint,
                       ctypes.c_uint, ctypes.c_void_p]
    fns[2].argtypes = [ctypes.c_uint, ctypes.c_int]
    return fns


def _shader(name: str) -> str:
    return (HERE / name).read_text()


def create_context():
    """A headless OpenGL 3.3+ context through EGL (no X server needed)."""
    import moderngl
    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as e:
        raise RuntimeError(f"cannot create an EGL OpenGL context ({e}); install libegl1 libgl1 "
                           "libgl1-mesa-dri (scripts/setup.sh does)") from None


def uv_sphere(rings: int = SPHERE_RINGS, segments: int = SPHERE_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere -> vertices (V, 3) float32 (also the normals), triangle indices (T*3,) int32."""
    th = np.linspace(0, np.pi, rings + 1)[:, None]
    ph = np.linspace(0, 2 * np.pi, segments + 1)[None, :]
    v = np.stack([np.sin(th) * np.cos(ph), np.cos(th) * np.ones_like(ph),
                  np.sin(th) * np.sin(ph)], -1).reshape(-1, 3)
    r, s = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = r * (segments + 1) + s
    b = a + segments + 1
    idx = np.stack([a, b, a + 1, a + 1, b, b + 1], -1).reshape(-1)
    return v.astype("f4"), idx.astype("i4")


def unit_cylinder(segments: int = CYLINDER_SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """Side of a radius-1 cylinder, y in [0, 1] -> interleaved (V, 6) pos+normal, indices."""
    ph = np.linspace(0, 2 * np.pi, segments + 1)
    ring = np.stack([np.cos(ph), np.zeros_like(ph), np.sin(ph)], -1)
    top = ring + [0.0, 1.0, 0.0]
    v = np.concatenate([np.c_[ring, ring], np.c_[top, ring]]).astype("f4")
    s = np.arange(segments)
    n = segments + 1
    idx = np.stack([s, s + n, s + 1, s + 1, s + n, s + n + 1], -1).reshape(-1)
    return v, idx.astype("i4")


def floor_grid(half_m: float = 10.0, step_m: float = 0.5) -> np.ndarray:
    """Line vertices (V, 6) pos+rgb on y = 0; the x axis red-ish, the z axis blue-ish."""
    ticks = np.arange(-half_m, half_m + 1e-9, step_m)
    rows = []
    for t in ticks:
        major = abs(t) < 1e-9
        cx = (0.7, 0.25, 0.25) if major else (0.3, 0.32, 0.35)
        cz = (0.25, 0.35, 0.8) if major else (0.3, 0.32, 0.35)
        rows += [(-half_m, 0, t, *cx), (half_m, 0, t, *cx), (t, 0, -half_m, *cz), (t, 0, half_m, *cz)]
    return np.array(rows, "f4")


class FootTrails:
    """The last `length` positions of each foot point with its contact state.

    push(feet_m (4, 3), present (4,), contact (4,) or None, t_ns); a jump back in time or a
    gap over `gap_s` clears the trails (a seek or a new take, not motion).
    """

    def __init__(self, length: int = 45, gap_s: float = 1.0):
        self.samples: collections.deque = collections.deque(maxlen=length)
        self.gap_ns = int(gap_s * 1e9)
        self.last_t_ns: int | None = None

    def push(self, feet_m, present, contact, t_ns: int) -> None:
        if self.last_t_ns is not None and not (0 <= t_ns - self.last_t_ns <= self.gap_ns):
            self.samples.clear()
        self.last_t_ns = t_ns
        c = np.full(4, -1, np.int8) if contact is None else np.asarray(contact, bool).astype(np.int8)
        self.samples.append((np.array(feet_m, float), np.array(present, bool), c))

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a (S, 3), b (S, 3), contact at b (S,) int8: 1 in contact, 0 not, -1 unknown, for
        consecutive samples of every foot point."""
        if len(self.samples) < 2:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int8)
        p = np.stack([s[0] for s in self.samples])          # (N, 4, 3)
        ok = np.stack([s[1] for s in self.samples])         # (N, 4)
        c = np.stack([s[2] for s in self.samples])
        keep = ok[1:] & ok[:-1]
        return p[:-1][keep], p[1:][keep], c[1:][keep]


class Scene:
    """Offscreen renderer. width, height -- image size in pixels; ctx -- an existing moderngl
    context (default: a new EGL one, which belongs to the calling thread)."""

    def __init__(self, width: int = 1280, height: int = 720, ctx=None):
        import moderngl
        self.width, self.height = int(width), int(height)
        self.ctx = ctx or create_context()
        ctx = self.ctx
        frag = _shader("mesh.frag.glsl")
        self.cyl_prog = ctx.program(vertex_shader=_shader("cylinder.vert.glsl"), fragment_shader=frag)
        self.sph_prog = ctx.program(vertex_shader=_shader("sphere.vert.glsl"), fragment_shader=frag)
        self.line_prog = ctx.program(vertex_shader=_shader("line.vert.glsl"),
                                     fragment_shader=_shader("line.frag.glsl"))
        sv, si = uv_sphere()
        self.cyl_inst = ctx.buffer(reserve=MAX_CYLINDERS * 11 * 4, dynamic=True)
        self.trail_inst = ctx.buffer(reserve=MAX_CYLINDERS * 11 * 4, dynamic=True)
        self.sph_inst = ctx.buffer(reserve=MAX_SPHERES * 8 * 4, dynamic=True)
        self.cyl_vao, self.trail_vao = (ctx.vertex_array(self.cyl_prog, [
            (ctx.buffer(cv.tobytes()), "3f 3f", "in_pos", "in_normal"),
            (inst, "3f 3f 1f 4f/i", "i_a", "i_b", "i_radius", "i_color"),
        ], index_buffer=ctx.buffer(ci.tobytes()), index_element_size=4)
            for (cv, ci), inst in ((unit_cylinder(), self.cyl_inst), (unit_cylinder(TRAIL_SEGMENTS), self.trail_inst)))
        self.sph_vao = ctx.vertex_array(self.sph_prog, [
            (ctx.buffer(sv.tobytes()), "3f", "in_pos"),
            (self.sph_inst, "3f 1f 4f/i", "i_center", "i_radius", "i_color"),
        ], index_buffer=ctx.buffer(si.tobytes()), index_element_size=4)
        grid = floor_grid()
        self.grid_vao = ctx.vertex_array(self.line_prog, [(ctx.buffer(grid.tobytes()), "3f 3f",
                                                           "in_pos", "in_color")])
        light = np.array([0.4, 0.8, 0.45])
        for prog in (self.cyl_prog, self.sph_prog):
            prog["u_light_dir"].value = tuple(light / np.linalg.norm(light))
        self.fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((self.width, self.height))],
                                   depth_attachment=ctx.depth_renderbuffer((self.width, self.height)))
        self.image = np.empty((self.height, self.width, 3), np.uint8)
        self._gl = _gl_without_gil()
        self._depth_test = moderngl.DEPTH_TEST
        self._lines = moderngl.LINES

    def instances(self, view: PoseView | None, trails: FootTrails | None, more=()):
        """Per-instance float32 rows: cylinders (C, 11) = a, b, radius, rgba; spheres (S, 8);
        trail segments (T, 11) like the cylinders.
        more -- further people: [(PoseView, (3, 3) side colours)] (track_rgb)."""
        cyl, sph, trail = [], [], np.zeros((0, 11), "f4")
        if trails is not None:
            a, b, c = trails.segments()
            col = np.array([[0.5, 0.5, 0.5], [0.8, 0.2, 0.15], [0.1, 0.7, 0.2]])[c + 1]
            trail = np.c_[a, b, np.full(len(a), TRAIL_RADIUS_M), col, np.zeros(len(a))].astype("f4")[:MAX_CYLINDERS]
        for view, rgb in [(view, SIDE_RGB), *more]:
            if view is None or not view.present.any():
                continue
            a, b, side = bone_segments(view)
            cyl.append(np.c_[a, b, np.full(len(a), BONE_RADIUS_M), rgb[side], np.zeros(len(a))])
            j = np.flatnonzero(view.present & _NOT_FOOT)
            sph.append(np.c_[view.points_m[j], np.full(len(j), JOINT_RADIUS_M),
                             rgb[joint_sides()[j]], np.zeros(len(j))])
            fp = view.feet_present
            if view.contact is None:
                col = np.tile(GREY, (4, 1))
            else:
                col = np.where(view.contact[:, None], GREEN, RED)
            sph.append(np.c_[view.feet_m[fp], np.full(fp.sum(), MARKER_RADIUS_M), col[fp], np.ones(fp.sum())])
        cyl = np.concatenate(cyl).astype("f4") if cyl else np.zeros((0, 11), "f4")
        sph = np.concatenate(sph).astype("f4") if sph else np.zeros((0, 8), "f4")
        return cyl[:MAX_CYLINDERS], sph[:MAX_SPHERES], trail

    def render(self, view: PoseView | None, camera: OrbitCamera,
               trails: FootTrails | None = None, more=()) -> np.ndarray:
        """Draw one frame; returns self.image (H, W, 3) uint8 BGR, overwritten by the next call.
        more -- further people, as in instances()."""
        ctx = self.ctx
        vp = (FLIP_Y @ camera.view_proj(self.width, self.height)).T.astype("f4").tobytes()
        for prog in (self.cyl_prog, self.sph_prog, self.line_prog):
            prog["u_view_proj"].write(vp)
        cyl, sph, trail = self.instances(view, trails, more)
        self.fbo.use()
        ctx.enable(self._depth_test)
        ctx.clear(*BACKGROUND[::-1], 1.0)        # BGR like the shaders
        self.grid_vao.render(self._lines)
        if len(cyl):
            self.cyl_inst.write(cyl.tobytes())
            self.cyl_vao.render(instances=len(cyl))
        if len(trail):
            self.trail_inst.write(trail.tobytes())
            self.trail_vao.render(instances=len(trail))
        if len(sph):
            self.sph_inst.write(sph.tobytes())
            self.sph_vao.render(instances=len(sph))
        if self._gl is None:
            self.fbo.read_into(self.image, components=3)
        else:                                    # the same bytes, without holding the GIL
            finish, read_pixels, pixel_store = self._gl
            pixel_store(GL_PACK_ALIGNMENT, 1)
            finish()
            read_pixels(0, 0, self.width, self.height, GL_RGB, GL_UNSIGNED_BYTE, self.image.ctypes.data)
        return self.image

    def release(self) -> None:
        self.ctx.release()
