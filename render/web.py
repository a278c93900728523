"""`web:PORT` (or `web:HOST:PORT`): the preview in a browser, for headless boxes and SSH.

A stdlib ThreadingHTTPServer on its own thread (loopback by default; pass a host to listen
elsewhere) serves:
    /             the page (render/preview.html): shows frames by long-polling /frame.jpg,
                  drag to orbit, wheel to zoom (POSTs to /camera)
    /frame.jpg    the newest JPEG; ?after=SEQ waits (up to 1 s) for a newer one than SEQ;
                  the X-Frame-Seq header tells the sequence number, X-Frame-Index the
                  pipeline's frame index of the image (the page's caption shows it)
    /stream.mjpg  the same frames as multipart/x-mixed-replace (MJPEG: VLC, ffplay, <img>)
    /stats.json   rendered, dropped, fps, clients
Rendering is the same latest-wins render thread as the other preview sinks, niced (`nice`,
10: it takes only CPU time the pipeline leaves over), and on demand (`on_demand`, the
default): a frame is rendered and JPEG-encoded only when a client waits for a newer image,
so the preview costs nothing while nobody watches and renders only as fast as its clients
read. A slow or absent browser never slows the pipeline (there is only ever one newest JPEG).

Strangers cannot break it (docs/preview.md):
- it listens on loopback only, unless `allow_remote = true` (graph params, or
  `--param web.allow_remote=true`): then any host given in web:HOST:PORT;
- at most MAX_CLIENTS connections at once (the next get a 503 and are closed), and a
  socket timeout of TIMEOUT_S on every read and write: a slow or stalled client is dropped;
- strict parsing: a bad query (?after=abc), Content-Length (abc, negative, over 4 KiB) or
  body is a 400 (413 for too long), never a traceback; camera events take finite numbers
  within bounds only (dx, dy px; zoom steps);
- a POST must name this server in Host (no DNS rebinding) and, when the browser sends an
  Origin, come from this server's own page, with Content-Type application/json (which a
  cross-site form cannot send): another web page the user visits cannot move the camera.
"""
from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import cv2
import numpy as np

from planted.stream.errors import ConfigError
from planted.stream.transport import LOOPBACK

from .sinks import RenderSink, WebOptions

log = logging.getLogger("planted")
PAGE = Path(__file__).resolve().parent / "preview.html"
MAX_CLIENTS = 16
TIMEOUT_S = 5.0
MAX_BODY_BYTES = 4096
MAX_DRAG_PX = 1e4          # one camera event: |dx|, |dy| in px of drag
MAX_ZOOM_STEPS = 100
MAX_SEQ = 1 << 62


class BadRequest(Exception):
    def __init__(self, code: int, why: str):
        super().__init__(why)
        self.code = code


def camera_numbers(msg) -> tuple[float, float, float]:
    """A POST /camera body -> (dx, dy, zoom), finite and bounded; BadRequest otherwise."""
    if not isinstance(msg, dict) or not set(msg) <= {"dx", "dy", "zoom"}:
        raise BadRequest(400, 'want a JSON object with dx, dy and/or zoom')
    out = []
    for key, lim in (("dx", MAX_DRAG_PX), ("dy", MAX_DRAG_PX), ("zoom", MAX_ZOOM_STEPS)):
        v = msg.get(key, 0)
        if type(v) not in (int, float) or not (math.isfinite(v) and abs(v) <= lim):
            raise BadRequest(400, f"{key} must be a finite number within ±{lim:g}")
        out.append(float(v))
    return out[0], out[1], out[2]


class _Server(ThreadingHTTPServer):
    """ThreadingHTTPServer with a cap on concurrent connections and one-line errors."""
    daemon_threads = True

    def __init__(self, addr, handler, max_clients: int = MAX_CLIENTS):
        self.slots = threading.BoundedSemaphore(max_clients)
        self.refused = 0
        super().__init__(addr, handler)

    def process_request(self, request, client_address):
        if not self.slots.acquire(blocking=False):
            self.refused += 1
            try:
                request.settimeout(1.0)
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 13\r\n"
                                b"Connection: close\r\nRetry-After: 1\r\n\r\ntoo many now\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except Exception:
            self.slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()

    def handle_error(self, request, client_address):      # no traceback for a client's mistake
        import sys
        e = sys.exc_info()[1]
        log.debug("web: %s: %s: %s", client_address[0], type(e).__name__, e)


def parse_host_port(arg: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    host, _, port = arg.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(f"web:{arg}: want web:PORT or web:HOST:PORT, e.g. web:8080") from None
    if not 0 <= p <= 65535:
        raise ConfigError(f"web:{arg}: port {p} out of range")
    return host or default_host, p


class _Latest:
    """The newest JPEG and its sequence number; waiters are woken on each new frame.
    on_wait() is called (lock held) when a client starts waiting for a newer JPEG than the
    newest: the on-demand sink renders its held frame then."""

    def __init__(self, on_wait=None):
        self.cv = threading.Condition()
        self.jpeg = b""
        self.seq = 0
        self.index = -1             # the frame index the JPEG shows
        self.waiting = 0            # clients waiting for a newer JPEG now
        self.on_wait = on_wait

    def set(self, jpeg: bytes, index: int = -1) -> None:
        with self.cv:
            self.jpeg, self.seq, self.index = jpeg, self.seq + 1, index
            self.cv.notify_all()

    def wait_newer(self, after: int, timeout_s: float) -> tuple[int, bytes]:
        with self.cv:
            if self.seq <= after:
                self.waiting += 1
                try:
                    if self.on_wait is not None:
                        self.on_wait()
                    self.cv.wait_for(lambda: self.seq > after, timeout_s)
                finally:
                    self.waiting -= 1
            return self.seq, self.jpeg

    def newest(self) -> tuple[int, bytes, int]:
        with self.cv:
            return self.seq, self.jpeg, self.index


def _handler(sink: "WebSink"):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        timeout = TIMEOUT_S                 # every read and write on the socket

        def log_message(self, fmt, *args):          # keep the run's log clean
            log.debug("web: " + fmt, *args)

        def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None):
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _refuse(self, e: BadRequest):
            self.close_connection = True
            self._send(e.code, f"{e}\n".encode(), "text/plain; charset=utf-8", {"Connection": "close"})

        def do_GET(self):
            try:
                self._get()
            except BadRequest as e:
                self._refuse(e)

        def do_POST(self):
            try:
                self._post()
            except BadRequest as e:
                self._refuse(e)

        def _get(self):
            url = urlparse(self.path)
            try:
                q = parse_qs(url.query, strict_parsing=bool(url.query), max_num_fields=8)
            except ValueError:
                raise BadRequest(400, "bad query string") from None
            if url.path in ("/", "/index.html"):
                self._send(200, PAGE.read_bytes(), "text/html; charset=utf-8")
            elif url.path == "/frame.jpg":
                text = q.get("after", ["0"])[0] or "0"
                if not (text.isascii() and text.isdigit() and len(text) <= 19 and int(text) < MAX_SEQ):
                    raise BadRequest(400, "after must be a frame sequence number")
                sink.latest.wait_newer(int(text), 1.0)
                seq, jpeg, index = sink.latest.newest()       # the image and its index, together
                if not jpeg:
                    self._send(204, b"", "image/jpeg", {"X-Frame-Seq": "0"})
                else:
                    self._send(200, jpeg, "image/jpeg", {"X-Frame-Seq": str(seq), "X-Frame-Index": str(index)})
            elif url.path == "/stream.mjpg":
                self._mjpeg()
            elif url.path == "/stats.json":
                self._send(200, json.dumps(sink.stats()).encode(), "application/json")
            else:
                self._send(404, b"not found\n", "text/plain")

        def _post(self):
            url = urlparse(self.path)
            if url.path != "/camera":
                raise BadRequest(404, "not found")
            self._check_origin()
            length = self.headers.get("Content-Length")
            if length is None or not (length.isascii() and length.isdigit()):
                raise BadRequest(400, "Content-Length must be a number of bytes")
            n = int(length)
            if n > MAX_BODY_BYTES:
                raise BadRequest(413, f"body over {MAX_BODY_BYTES} bytes")
            body = self.rfile.read(n)
            if len(body) != n:
                raise BadRequest(400, "body shorter than its Content-Length")
            try:
                msg = json.loads(body or b"{}", parse_constant=_no_constant)
            except (ValueError, RecursionError):
                raise BadRequest(400, "body is not JSON") from None
            sink.camera_event(*camera_numbers(msg))
            self._send(204, b"", "text/plain")

        def _check_origin(self):
            """Host names this server (DNS rebinding), Origin (when sent) is its own page, and
            the body is declared JSON (a cross-site form cannot send that without CORS)."""
            host = (self.headers.get("Host") or "").strip().lower()
            if host not in sink.allowed_hosts():
                raise BadRequest(403, f"Host {host!r} is not this server")
            origin = self.headers.get("Origin")
            if origin is not None and origin.strip().lower() not in {f"http://{h}" for h in sink.allowed_hosts()}:
                raise BadRequest(403, f"Origin {origin!r} is not this server's page")
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                raise BadRequest(415, "Content-Type must be application/json")

        def _mjpeg(self):
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            seq = 0
            sink.clients += 1
            try:
                while not sink.stopping.is_set():
                    new, jpeg = sink.latest.wait_newer(seq, 1.0)
                    if new == seq or not jpeg:
                        continue
                    seq = new
                    self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                     + str(len(jpeg)).encode() + b"\r\n\r\n" + jpeg + b"\r\n")
            except (BrokenPipeError, ConnectionResetError, socket.timeout):
                pass                             # gone, or not reading: dropped
            finally:
                sink.clients -= 1
                self.close_connection = True
    return Handler


def _no_constant(x):
    raise ValueError(f"{x} is not a JSON number")


class WebSink(RenderSink):
    """host, port -- where to listen (port 0 picks a free one: see .port after setup);
    quality -- JPEG quality 1..100; allow_remote -- listen on a host beyond loopback
    (off: web:HOST:PORT with such a host is a config error); max_clients -- connections
    served at once."""
    Options = WebOptions

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, width: int = 960,
                 height: int = 540, quality: int = 80, allow_remote: bool = False,
                 max_clients: int = MAX_CLIENTS, on_demand: bool = True, nice: int = 10,
                 sched_idle: bool = True, max_fps: float = 0.0, **params):
        super().__init__(width, height, nice, sched_idle, **params)
        if host not in LOOPBACK and allow_remote is not True:
            raise ConfigError(f"web:{host}:{port}: {host} is not loopback; the preview listens beyond "
                              "this machine only with allow_remote = true (--param web.allow_remote=true)")
        if type(max_clients) is not int or not 1 <= max_clients <= 1024:
            raise ConfigError(f"web: max_clients must be an integer in [1, 1024], not {max_clients!r}")
        self.allow_remote, self.max_clients = allow_remote, max_clients
        self.host, self.port, self.quality = host, int(port), int(quality)
        self.on_demand = bool(on_demand)
        if not (isinstance(max_fps, (int, float)) and 0 <= max_fps <= 1000):
            raise ConfigError(f"web: max_fps must be a number in [0, 1000], not {max_fps!r}")
        self.min_interval_s = 1.0 / max_fps if max_fps else 0.0
        self._last_render_s = -1e9      # when the newest render was handed over (monotonic s)
        self.latest = _Latest(self._client_waits if self.on_demand else None)
        self._held = None               # on demand: the newest frame, not rendered (yet)
        self._held_lock = threading.Lock()
        self.stopping = threading.Event()
        self.clients = 0
        self._server = None
        self._thread = None
        self._cam_dirty = False
        self._cam_lock = threading.Lock()
        self._pending = [0.0, 0.0, 0.0]

    @classmethod
    def from_spec(cls, arg: str, run=None, **params) -> "WebSink":
        host, port = parse_host_port(arg or "8080")
        return cls(host, port, **params)

    def allowed_hosts(self) -> set[str]:
        """Host header values that name this server."""
        names = {self.host.lower()}
        if self.host in LOOPBACK:
            names |= {"127.0.0.1", "localhost", "[::1]"}
        return {f"{h}:{self.port}" for h in names} | ({"localhost", "127.0.0.1"} if self.port == 80 else set())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def setup(self) -> None:
        try:
            self._server = _Server((self.host, self.port), _handler(self), self.max_clients)
        except OSError as e:
            raise ConfigError(f"web:{self.host}:{self.port}: cannot listen ({e})") from None
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="web-preview", daemon=True)
        self._thread.start()
        log.info("preview at %s", self.url)
        super().setup()

    def camera_event(self, dx: float, dy: float, zoom: float) -> None:
        if not all(math.isfinite(v) for v in (dx, dy, zoom)):     # NaN would blank the view for good
            raise ValueError("camera event: numbers must be finite")
        with self._cam_lock:                  # applied on the render thread (idle or next frame)
            self._pending = [self._pending[0] + dx, self._pending[1] + dy, self._pending[2] + zoom]
            self._cam_dirty = True

    def _apply_camera(self) -> bool:
        with self._cam_lock:
            if not self._cam_dirty:
                return False
            (dx, dy, zoom), self._pending, self._cam_dirty = self._pending, [0.0, 0.0, 0.0], False
        cam = self.loop.camera
        cam.orbit(dx, dy)
        cam.zoom(zoom)
        return True

    def idle(self) -> bool:
        return self._apply_camera()

    def write(self, frame) -> None:
        """On demand: a frame is rendered only when a client waits for a newer JPEG and the
        render thread is free (it would otherwise only replace one in its mailbox); else it
        is held, and a held frame replaced by a newer one is counted `unwatched`. So
        rendered + dropped + unwatched = frames written, and nobody watching costs nothing."""
        if not self.on_demand or self.loop is None:
            self.render(frame)
            return
        with self._held_lock:
            if self.latest.waiting and not self.loop.busy and self._due():
                self._drop_held()
                self.render(frame)
            else:
                self._drop_held()
                self._held = frame
                self.loop.arrived()

    def _drop_held(self) -> None:
        if self._held is not None:
            self._held = None
            self.counters["unwatched"] += 1

    def _due(self) -> bool:
        """max_fps allows a render now (and then it counts as the newest)."""
        now = time.monotonic()
        if now - self._last_render_s < self.min_interval_s:
            return False
        self._last_render_s = now
        return True

    def _client_waits(self) -> None:
        """A client started waiting for a newer JPEG (HTTP thread): render the held frame now
        (with max_fps, once it is due: else the next frame written renders)."""
        with self._held_lock:
            frame = self._held
            if frame is None or not self._due():
                return
            self._held = None
        self.render(frame, new_input=False)

    def teardown(self) -> None:
        with self._held_lock:           # the end: the held frame was never shown
            self._drop_held()
        super().teardown()

    def emit(self, img: np.ndarray, frame) -> None:
        self._apply_camera()
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if ok:
            self.latest.set(buf.tobytes(), int(frame.frame))

    def stats(self) -> dict:
        st = self.loop.stats() if self.loop else {}
        return {**st, "seq": self.latest.seq, "clients": self.clients,
                "unwatched": int(self.counters.get("unwatched", 0))}

    def close(self) -> None:
        self.stopping.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
