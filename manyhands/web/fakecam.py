"""Clips for Chromium's fake camera (``--use-file-for-fake-video-capture=CLIP.y4m``), for tests and benchmarks."""

from __future__ import annotations

import asyncio
import subprocess
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Self

import numpy as np

from manyhands.errors import UserError


def write_y4m(path: str | Path, frames: Iterable[np.ndarray], fps: int = 30) -> Path:
    """Write RGB frames (H, W, 3) uint8, all one even size, as a YUV4MPEG2 4:2:0 clip; returns the path."""
    import cv2

    path = Path(path)
    with path.open("wb") as f:
        header_written = False
        for rgb in frames:
            height, width = rgb.shape[:2]
            if not header_written:
                if width % 2 or height % 2:
                    raise UserError(f"4:2:0 needs an even frame size, got {width}x{height}")
                f.write(f"YUV4MPEG2 W{width} H{height} F{int(fps)}:1 Ip A1:1 C420jpeg\n".encode())
                header_written = True
            # OpenCV's I420 is the Y plane, then U, then V: exactly a y4m frame's body.
            f.write(b"FRAME\n" + cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YUV_I420).tobytes())
    if not header_written:
        raise UserError("no frames to write")
    return path


# Headless Chromium for the tests and the benchmark. --enable-unsafe-swiftshader: with no GPU,
# recent Chromium offers WebGL (the operator page's 3D view) only through SwiftShader when asked.
# The fake-ui flag grants the camera without a prompt; the backgrounding flags keep a page that is
# not in front (the camera page, beside the operator page) sending at the camera's rate.
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
    "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream", "--enable-unsafe-swiftshader",
    "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
)
CHROMIUM_PATHS = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")


def find_chromium() -> str | None:
    """The system Chromium's path ($MANYHANDS_CHROMIUM first), or None when there is none."""
    import os

    for candidate in (os.environ.get("MANYHANDS_CHROMIUM"), *CHROMIUM_PATHS):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


def launch_chromium(playwright, clip: str | Path, executable: str | None = None):
    """A headless Chromium (Playwright browser) whose camera plays ``clip`` (a .y4m file) in a loop."""
    executable = executable or find_chromium()
    if executable is None:
        raise FileNotFoundError("no Chromium found: run scripts/install_chromium.sh")
    return playwright.chromium.launch(executable_path=executable, headless=True,
                                      args=[*CHROMIUM_FLAGS, f"--use-file-for-fake-video-capture={clip}"])


async def _open_windows(endpoint: str, urls: list[str], window: tuple[int, int], timeout: float) -> None:
    """Open each URL in a window of its own (a background tab would be throttled) over the DevTools protocol."""
    import aiohttp

    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=None, connect=timeout)) as http, \
            http.ws_connect(endpoint) as ws:
        for i, url in enumerate(urls, start=1):
            await ws.send_json({"id": i, "method": "Target.createTarget",
                                "params": {"url": url, "newWindow": True, "width": window[0], "height": window[1]}})
            while True:
                reply = await asyncio.wait_for(ws.receive_json(), timeout)
                if reply.get("id") == i:
                    break
            if "error" in reply:
                raise RuntimeError(f"Chromium did not open {url}: {reply['error']}")


class PlainChromium:
    """A headless Chromium process with one window per URL and no automation attached (for the benchmark).

    Headless Chromium opens one page from its command line; the others are opened,
    each in a window of its own, by one DevTools command, and the connection is
    closed. With nothing driving the pages, nothing but the browser and the server
    shares the machine (Playwright, for one, forwards every websocket frame to its client).
    """

    def __init__(self, clip: str | Path, urls: list[str], profile: str | Path, executable: str | None = None,
                 window: tuple[int, int] = (1100, 640), timeout: float = 20.0) -> None:
        executable = executable or find_chromium()
        if executable is None:
            raise FileNotFoundError("no Chromium found: run scripts/install_chromium.sh")
        profile = Path(profile)
        profile.mkdir(parents=True, exist_ok=True)
        active = profile / "DevToolsActivePort"
        active.unlink(missing_ok=True)
        self.process = subprocess.Popen(
            [executable, *CHROMIUM_FLAGS, f"--use-file-for-fake-video-capture={clip}", f"--user-data-dir={profile}",
             "--remote-debugging-port=0", f"--window-size={window[0]},{window[1]}", urls[0]],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while not (active.exists() and active.read_text().strip()):
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.close()
                raise RuntimeError("Chromium did not start its DevTools endpoint")
            time.sleep(0.05)
        port, path = active.read_text().split()[:2]
        if urls[1:]:
            asyncio.run(_open_windows(f"ws://127.0.0.1:{port}{path}", urls[1:], window, timeout))

    def close(self) -> None:
        """Stop the browser."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:  # a browser that will not stop is killed
                self.process.kill()
                self.process.wait(10)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def hand_clip(path: str | Path, frames: int = 60, fps: int = 30, sway_px: float = 6.0) -> Path:
    """A clip of the drawn open hand (which MediaPipe detects), swaying a little and looping without a jump."""
    from manyhands.perception.drawn_hand import draw_open_hand, open_hand_landmarks

    images = (draw_open_hand(open_hand_landmarks((320 + sway_px * np.sin(2 * np.pi * i / frames), 420)), seed=i)[0]
              for i in range(frames))
    return write_y4m(path, images, fps)


def shrink_png(path: str | Path, colors: int = 96) -> Path:
    """Re-save a screenshot as a palette PNG (a fraction of the size, for the docs); returns the path."""
    from PIL import Image

    path = Path(path)
    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)
    return path
