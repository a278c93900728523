"""web:PORT preview: real HTTP on loopback, and the page in headless Chromium (Debian's
`chromium`) driven over the DevTools protocol (--remote-debugging-pipe: JSON messages
separated by NUL on fds 3/4, so no websocket library is needed)."""
from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from tests.testpose import walk_frames
from planted.render.web import WebSink, parse_host_port
from planted.stream.errors import ConfigError

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture
def web():
    sink = WebSink("127.0.0.1", 0, width=640, height=360)
    sink.setup()
    yield sink
    sink.teardown()


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, dict(r.headers), r.read()


class Feeder(threading.Thread):
    """Writes a walk into the sink at `fps` until stopped (like a live pipeline)."""

    def __init__(self, sink, fps=30.0):
        super().__init__(daemon=True)
        self.sink, self.fps, self.stop = sink, fps, threading.Event()
        self.written = 0

    def run(self):
        frames = walk_frames(60, fps=self.fps, speed_mps=0.6)
        i = 0
        while not self.stop.is_set():
            f = frames[i % len(frames)].copy()
            f.frame, f.t_ns = i, int(i / self.fps * 1e9)
            f.stamp("source")
            self.sink.write(f)
            i += 1
            self.written = i
            time.sleep(1 / self.fps)


def test_parse_host_port():
    assert parse_host_port("8080") == ("127.0.0.1", 8080)
    assert parse_host_port("0.0.0.0:9000") == ("0.0.0.0", 9000)
    with pytest.raises(ConfigError, match="web:PORT"):
        parse_host_port("abc")


def test_http_endpoints_serve_new_frames(web):
    base = web.url
    code, _, page = _get(base)
    assert code == 200 and b"/frame.jpg" in page
    for f in walk_frames(3):
        web.write(f)
    web.flush()
    code, h, jpg = _get(base + "frame.jpg?after=0")
    assert code == 200 and jpg[:2] == b"\xff\xd8"
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (360, 640, 3) and img.std() > 5
    seq = int(h["X-Frame-Seq"])
    web.write(walk_frames(5)[4])
    code, h2, _ = _get(base + f"frame.jpg?after={seq}")
    assert int(h2["X-Frame-Seq"]) > seq
    assert h["X-Frame-Index"] == "2" and h2["X-Frame-Index"] == "4"   # the caption shows the image's frame
    stats = json.loads(_get(base + "stats.json")[2])
    # Latest wins, on demand: every frame written was rendered, or counted as dropped (replaced
    # in the render mailbox) or unwatched (replaced while no client waited).
    web.flush()
    stats = json.loads(_get(base + "stats.json")[2])
    assert stats["rendered"] + stats["dropped"] + stats["unwatched"] == 4 and stats["rendered"] >= 2
    req = urllib.request.Request(base + "camera", data=b'{"dx": 30, "zoom": 1}', method="POST",
                                 headers={"Content-Type": "application/json"})
    assert urllib.request.urlopen(req, timeout=5).status == 204
    with pytest.raises(urllib.error.HTTPError, match="404"):
        _get(base + "nope")


def test_mjpeg_stream_yields_jpeg_parts(web):
    feeder = Feeder(web)
    feeder.start()
    try:
        with urllib.request.urlopen(web.url + "stream.mjpg", timeout=5) as r:
            assert "multipart/x-mixed-replace" in r.headers["Content-Type"]
            data = b""
            while data.count(b"--frame") < 3:
                data += r.read1(65536)
        parts = [p for p in data.split(b"--frame") if b"\xff\xd8" in p]
        assert len(parts) >= 2
    finally:
        feeder.stop.set()
        feeder.join()


class Cdp:
    """Minimal Chrome DevTools Protocol client over --remote-debugging-pipe."""

    def __init__(self, user_dir: str):
        to_chrome_r, self._w = os.pipe()
        self._r, from_chrome_w = os.pipe()

        def fds():                       # the child reads fd 3 and writes fd 4
            os.dup2(to_chrome_r, 3)
            os.dup2(from_chrome_w, 4)

        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run", "--mute-audio",
             "--disable-dev-shm-usage", f"--user-data-dir={user_dir}", "--remote-debugging-pipe",
             "--window-size=800,500", "about:blank"],
            preexec_fn=fds, close_fds=False,   # close_fds would run after fds() and close 3/4
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._buf = b""
        self._id = 0
        self.session = None

    def call(self, method: str, timeout_s: float = 20.0, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if self.session and not method.startswith("Target."):
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]
            import select
            ready, _, _ = select.select([self._r], [], [], 0.5)
            if ready:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self._buf += chunk
        raise TimeoutError(f"no DevTools reply to {method} in {timeout_s} s")

    def attach_page(self):
        targets = self.call("Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]

    def screenshot(self) -> np.ndarray:
        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

    def evaluate(self, expr: str):
        return self.call("Runtime.evaluate", expression=expr, returnByValue=True)["result"].get("value")

    def close(self):
        try:
            self.call("Browser.close", timeout_s=5)
        except Exception:
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        os.close(self._w)
        os.close(self._r)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install -y chromium; .ci/run does)")
def test_page_in_headless_chromium_shows_changing_frames(web, tmp_path):
    feeder = Feeder(web)
    feeder.start()
    cdp = Cdp(str(tmp_path / "chromium-profile"))
    try:
        cdp.attach_page()
        cdp.call("Page.enable")
        cdp.call("Page.navigate", url=web.url)
        end = time.monotonic() + 30
        while time.monotonic() < end and (cdp.evaluate("window.framesShown || 0") or 0) < 3:
            time.sleep(0.2)
        shown0 = cdp.evaluate("window.framesShown")
        assert shown0 >= 3, "the page showed fewer than 3 frames in 30 s"
        a = cdp.screenshot()
        time.sleep(1.0)
        b = cdp.screenshot()
        shown1 = cdp.evaluate("window.framesShown")
        assert shown1 > shown0
        assert a.std() > 10 and b.std() > 10, "screenshot is blank"
        # The picture itself moved: the walking skeleton and overlay text differ.
        changed = np.mean(np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 30)
        assert changed > 0.001, f"only {changed:.4%} of pixels changed in 1 s"
        # the page swaps the image's src for every frame: sampled mid-swap it reads [0, 0]
        # (seen under load), so read the size of a loaded image
        nat, end = [0, 0], time.monotonic() + 5
        while nat == [0, 0] and time.monotonic() < end:
            nat = cdp.evaluate("[document.getElementById('view').naturalWidth, "
                               "document.getElementById('view').naturalHeight]")
            if nat == [0, 0]:
                time.sleep(0.05)
        assert nat == [640, 360]
    finally:
        cdp.close()
        feeder.stop.set()
        feeder.join()


def test_on_demand_renders_only_what_a_reader_takes(web):
    """No client: nothing rendered (counted unwatched). A reader that long-polls like the
    page, slower than the stream: about one render per image it takes, not per frame."""
    feeder = Feeder(web, fps=60.0)
    feeder.start()
    try:
        time.sleep(0.5)
        assert web.loop.rendered == 0 and web.counters["unwatched"] > 5
        seq, taken, t_end = 0, 0, time.monotonic() + 1.5
        while time.monotonic() < t_end:
            code, h, jpg = _get(web.url + f"frame.jpg?after={seq}")
            assert code == 200 and jpg[:2] == b"\xff\xd8"
            seq, taken = int(h["X-Frame-Seq"]), taken + 1
            time.sleep(0.1)                                 # a slow reader: ~8 images/s
    finally:
        feeder.stop.set()
        feeder.join()
    web.flush()
    assert taken >= 3
    assert web.loop.rendered <= taken + 2, f"{web.loop.rendered} renders for {taken} images read"
    assert feeder.written > 3 * taken                       # the stream ran far faster than the reader
    stats = json.loads(_get(web.url + "stats.json")[2])
    held = int(web._held is not None)                       # the newest, counted at teardown
    assert stats["rendered"] + stats["dropped"] + stats["unwatched"] + held == feeder.written
    # the HUD's rates on demand: the stream's (every frame written) and the reader's images
    assert 30 < stats["input_fps"] < 75, stats          # the feeder's 60 fps, sleep-paced
    assert 2 < stats["render_fps"] < 15, stats          # ~8 images/s taken


def test_on_demand_off_renders_unwatched(tmp_path):
    sink = WebSink("127.0.0.1", 0, width=320, height=180, on_demand=False)
    sink.setup()
    feeder = Feeder(sink)
    feeder.start()
    try:
        time.sleep(0.5)
    finally:
        feeder.stop.set()
        feeder.join()
        sink.teardown()
    assert sink.counters["rendered"] > 3 and sink.counters["unwatched"] == 0


def test_max_fps_caps_the_renders_a_greedy_reader_gets():
    """max_fps: a reader that asks again at once still gets at most that many images a second;
    the frames between are held and counted unwatched, as for a slow reader."""
    sink = WebSink("127.0.0.1", 0, width=320, height=180, max_fps=8.0)
    sink.setup()
    feeder = Feeder(sink, fps=60.0)
    feeder.start()
    try:
        seq, t_end = 0, time.monotonic() + 1.5
        t_first = None
        while time.monotonic() < t_end:
            code, h, _ = _get(sink.url + f"frame.jpg?after={seq}")
            if code == 200:
                seq = int(h["X-Frame-Seq"])
                t_first = t_first or time.monotonic()
    finally:
        feeder.stop.set()
        feeder.join()
        sink.teardown()
    rendered = sink.counters["rendered"]
    assert 4 <= rendered <= 8 * (time.monotonic() - t_first) + 3, rendered
    assert sink.counters["unwatched"] > 3 * rendered
    with pytest.raises(ConfigError, match="max_fps"):
        WebSink("127.0.0.1", 0, max_fps=-1)
