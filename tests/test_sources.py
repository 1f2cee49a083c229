"""Frame and landmark sources behind one interface; hardware ones against stand-in devices."""

from __future__ import annotations

import itertools
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from manyhands.data.landmark_stream import write_landmark_stream
from manyhands.perception.sources import (
    FrameSource,
    LandmarkSource,
    LandmarkStreamSource,
    RealSenseSource,
    Record3DSource,
    SourceDisconnected,
    SourceError,
    SourceUnavailable,
    VideoFileSource,
    WebcamSource,
    make_source,
    open_source,
    register_source,
    registered_sources,
)
from manyhands.perception.sources.record3d_source import resize_nearest
from manyhands.perception.types import CameraFrame, LandmarkFrame


def _write_video(path: Path, n: int = 12, fps: float = 20.0, size: tuple[int, int] = (64, 48)) -> Path:
    """A short MJPG video: frame i is red with brightness growing with i."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for i in range(n):
        bgr = np.zeros((size[1], size[0], 3), np.uint8)
        bgr[..., 2] = 60 + 15 * i  # red channel in OpenCV's BGR order
        writer.write(bgr)
    writer.release()
    return path


# ------------------------------------------------------------------ video, webcam


def test_video_file_source(tmp_path: Path) -> None:
    path = _write_video(tmp_path / "clip.avi")
    source = VideoFileSource(path)
    assert isinstance(source, FrameSource) and source.kind == "camera" and not source.is_open
    with pytest.raises(SourceError, match="not open"):
        source.read()
    with source:
        assert source.fps == 20.0 and source.frame_count == 12 and source.intrinsics is None
        frames = list(source)
        assert source.read() is None  # stays at the end
    assert not source.is_open
    assert [f.index for f in frames] == list(range(12))
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(12) / 20.0)
    first = frames[0]
    assert first.rgb.shape == (48, 64, 3) and first.rgb.dtype == np.uint8 and first.depth is None
    assert first.rgb[..., 0].mean() > 40 and first.rgb[..., 2].mean() < 10  # RGB order, not BGR
    assert frames[-1].rgb[..., 0].mean() > first.rgb[..., 0].mean()
    # Reopening starts over; an explicit rate and intrinsics are honoured.
    k = np.diag([500.0, 500.0, 1.0])
    with VideoFileSource(path, fps=10.0, intrinsics=k) as again:
        frame = again.read()
        second = again.read()
    assert frame.index == 0 and second.timestamp == pytest.approx(0.1)
    np.testing.assert_array_equal(frame.intrinsics, k)


def test_video_file_source_decodes_on_the_reading_thread(tmp_path: Path) -> None:
    path = _write_video(tmp_path / "clip.avi")
    with VideoFileSource(path) as default:
        expected = [f.rgb for f in default]
    with VideoFileSource(path, decode_threads=1) as single:
        assert single._capture.get(cv2.CAP_PROP_N_THREADS) == 1
        got = [f.rgb for f in single]
    assert len(got) == len(expected) == 12
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="decode_threads"):
        VideoFileSource(path, decode_threads=0)


def test_video_file_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        VideoFileSource(tmp_path / "absent.mp4").open()
    bogus = tmp_path / "bogus.mp4"
    bogus.write_text("not a video")
    with pytest.raises(ValueError, match="cannot decode"):
        VideoFileSource(bogus).open()
    with pytest.raises(ValueError, match="3, 3"):
        VideoFileSource(bogus, intrinsics=np.eye(4))


class FakeCapture:
    """Stands in for cv2.VideoCapture: ``frames`` good reads, then failures."""

    def __init__(self, frames: int, opened: bool = True) -> None:
        self.left, self.opened, self.released = frames, opened, False
        self.props: dict[int, float] = {cv2.CAP_PROP_FPS: 30.0}

    def isOpened(self) -> bool:
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.left <= 0:
            return False, None
        self.left -= 1
        bgr = np.zeros((4, 6, 3), np.uint8)
        bgr[..., 0] = 255  # blue in BGR
        return True, bgr

    def release(self) -> None:
        self.released = True


def test_webcam_source_with_a_stand_in_camera() -> None:
    capture = FakeCapture(frames=3)
    source = WebcamSource(2, width=6, height=4, capture_factory=lambda index: capture, max_failed_reads=2)
    with source:
        assert source.fps == 30.0 and capture.props[cv2.CAP_PROP_FRAME_WIDTH] == 6
        frames = [source.read() for _ in range(3)]
        with pytest.raises(SourceDisconnected, match="webcam 2"):
            source.read()
    assert capture.released
    assert [f.index for f in frames] == [0, 1, 2]
    assert all(b.timestamp >= a.timestamp for a, b in itertools.pairwise(frames))
    assert frames[0].rgb[0, 0].tolist() == [0, 0, 255]  # converted to RGB

    closed = FakeCapture(frames=0, opened=False)
    with pytest.raises(SourceUnavailable, match="no webcam at index 5"):
        WebcamSource(5, capture_factory=lambda index: closed).open()


# ------------------------------------------------------------------ Record3D


class FakeRecord3D:
    """A stand-in ``record3d`` module: one device streaming ``n_frames`` RGB-D frames, then stopping."""

    def __init__(self, n_frames: int = 3, device_type: int = 1, devices: int = 1, rgb_size=(8, 6)) -> None:
        fake = self
        self.n_frames, self.device_type, self.rgb_size = n_frames, device_type, rgb_size
        self.sessions: list = []

        class Record3DStream:
            @staticmethod
            def get_connected_devices() -> list:
                return [SimpleNamespace(product_id=1, udid=f"dev{i}") for i in range(devices)]

            def __init__(self) -> None:
                self.on_new_frame = lambda: None
                self.on_stream_stopped = lambda: None
                self.disconnected = False
                self.sent = 0
                fake.sessions.append(self)

            def connect(self, device: SimpleNamespace) -> bool:
                self.device = device
                return True

            def push(self) -> None:
                """The device thread: deliver one frame, or report the stream stopped."""
                if self.sent < fake.n_frames:
                    self.sent += 1
                    self.on_new_frame()
                else:
                    self.on_stream_stopped()

            def get_rgb_frame(self) -> np.ndarray:
                w, h = fake.rgb_size
                rgb = np.zeros((h, w, 3), np.uint8)
                rgb[:, 0] = (255, 0, 0)  # leftmost column red
                return rgb

            def get_depth_frame(self) -> np.ndarray:
                depth = np.full((3, 4), 0.5, np.float32)  # half the RGB resolution
                depth[:, 0] = 0.4
                depth[1, 2] = np.nan  # unknown
                return depth

            def get_intrinsic_mat(self) -> SimpleNamespace:
                return SimpleNamespace(fx=10.0, fy=11.0, tx=2.0, ty=3.0)

            def get_device_type(self) -> int:
                return fake.device_type

            def disconnect(self) -> None:
                self.disconnected = True

        self.Record3DStream = Record3DStream


def _pushing(session, delay: float = 0.01) -> threading.Thread:
    """Deliver frames from another thread, as the real library does."""

    def run() -> None:
        for _ in range(10):
            time.sleep(delay)
            session.push()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_record3d_source_lidar() -> None:
    fake = FakeRecord3D(n_frames=2, device_type=1)
    source = Record3DSource(module=fake, timeout=1.0).open()
    session = fake.sessions[0]
    session.push()  # the first frame arrives before the first read
    frame = source.read()
    assert isinstance(frame, CameraFrame) and frame.rgb.shape == (6, 8, 3)
    assert frame.depth.shape == (6, 8) and frame.depth.dtype == np.float32
    assert frame.depth[0, 0] == 0.4 and frame.depth[5, 7] == 0.5  # nearest neighbour, no blending
    assert frame.depth[2, 4] == 0.0 and frame.depth[3, 5] == 0.0  # the unknown (NaN) reading became 0
    np.testing.assert_allclose(frame.intrinsics, [[10, 0, 2], [0, 11, 3], [0, 0, 1]])
    np.testing.assert_array_equal(source.intrinsics, frame.intrinsics)
    assert frame.rgb[0, 0].tolist() == [255, 0, 0]  # LiDAR (back) camera: not flipped
    _pushing(session)
    assert source.read().index == 1
    with pytest.raises(SourceDisconnected, match="stopped"):
        source.read()
    source.close()
    assert session.disconnected


def test_record3d_truedepth_is_unmirrored_and_timeouts_raise() -> None:
    fake = FakeRecord3D(n_frames=5, device_type=0)
    with Record3DSource(module=fake, timeout=0.2) as source:
        fake.sessions[0].push()
        frame = source.read()
        assert frame.rgb[0, -1].tolist() == [255, 0, 0]  # flipped back: the red column is now on the right
        assert frame.depth[0, -1] == pytest.approx(0.4)
        assert frame.intrinsics[0, 2] == pytest.approx(8 - 1 - 2.0)
        with pytest.raises(SourceDisconnected, match="no frame"):
            source.read()  # nothing pushed: times out
    with Record3DSource(module=fake, unmirror_truedepth=False) as raw:
        fake.sessions[-1].push()
        assert raw.read().rgb[0, 0].tolist() == [255, 0, 0]


def test_record3d_missing_device_or_package(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(SourceUnavailable, match="no Record3D device found"):
        Record3DSource(module=FakeRecord3D(devices=0)).open()
    with pytest.raises(SourceUnavailable, match="device 1 requested, 1 connected"):
        Record3DSource(device_index=1, module=FakeRecord3D()).open()
    monkeypatch.setitem(sys.modules, "record3d", None)  # makes `import record3d` fail
    with pytest.raises(SourceUnavailable, match=r"record3d is not installed: pip install record3d"):
        Record3DSource().open()


def test_resize_nearest() -> None:
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    up = resize_nearest(depth, 6, 4)
    assert up.shape == (4, 6) and set(np.unique(up)) == set(range(6))
    assert up[0, 0] == 0 and up[3, 5] == 5 and up[1, 2] == 1


# ------------------------------------------------------------------ RealSense


class FakeRealSense:
    """A stand-in ``pyrealsense2`` module: a camera delivering ``n_frames`` frame sets, then timing out."""

    def __init__(self, n_frames: int = 2, devices: int = 1) -> None:
        fake = self
        self.n_frames, self.enabled, self.stopped = n_frames, [], False
        self.stream = SimpleNamespace(color="color", depth="depth")
        self.format = SimpleNamespace(rgb8="rgb8", z16="z16")

        class Frame:
            def __init__(self, data: np.ndarray) -> None:
                self.data = data

            def get_data(self) -> np.ndarray:
                return self.data

            def __bool__(self) -> bool:
                return True

        class FrameSet:
            def __init__(self, i: int) -> None:
                self.i = i

            def get_timestamp(self) -> float:
                return 1000.0 + 33.0 * self.i  # device clock, ms

            def get_color_frame(self) -> Frame:
                return Frame(np.full((2, 3, 3), self.i, np.uint8))

            def get_depth_frame(self) -> Frame:
                return Frame(np.array([[500, 0, 1000], [250, 250, 250]], np.uint16))

        class Pipeline:
            def __init__(self) -> None:
                self.sent = 0

            def start(self, config: object) -> SimpleNamespace:
                intr = SimpleNamespace(fx=600.0, fy=601.0, ppx=320.5, ppy=240.5)
                sensor = SimpleNamespace(get_depth_scale=lambda: 0.001)
                device = SimpleNamespace(first_depth_sensor=lambda: sensor)
                stream = SimpleNamespace(as_video_stream_profile=lambda: SimpleNamespace(get_intrinsics=lambda: intr))
                return SimpleNamespace(get_device=lambda: device, get_stream=lambda kind: stream)

            def wait_for_frames(self, timeout_ms: int) -> FrameSet:
                if self.sent >= fake.n_frames:
                    raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
                self.sent += 1
                return FrameSet(self.sent - 1)

            def stop(self) -> None:
                fake.stopped = True

        class Config:
            def enable_device(self, serial: str) -> None:
                fake.serial = serial

            def enable_stream(self, *args: object) -> None:
                fake.enabled.append(args)

        class Align:
            def __init__(self, to: str) -> None:
                assert to == "color"

            def process(self, frames: FrameSet) -> FrameSet:
                return frames

        self.pipeline, self.config, self.align = Pipeline, Config, Align
        self.context = lambda: SimpleNamespace(query_devices=lambda: [object()] * devices)


def test_realsense_source_with_a_stand_in_camera() -> None:
    fake = FakeRealSense(n_frames=2)
    with RealSenseSource(serial="123", fps=30, module=fake) as source:
        assert fake.serial == "123" and len(fake.enabled) == 2 and source.fps == 30.0
        np.testing.assert_allclose(source.intrinsics, [[600, 0, 320.5], [0, 601, 240.5], [0, 0, 1]])
        first, second = source.read(), source.read()
        with pytest.raises(SourceDisconnected, match="no frame"):
            source.read()
    assert fake.stopped
    assert first.timestamp == 0.0 and second.timestamp == pytest.approx(0.033)
    np.testing.assert_allclose(first.depth, [[0.5, 0.0, 1.0], [0.25, 0.25, 0.25]])
    assert first.depth.dtype == np.float32 and second.rgb[0, 0, 0] == 1 and second.index == 1


def test_realsense_missing_device_or_package(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(SourceUnavailable, match="no RealSense camera found"):
        RealSenseSource(module=FakeRealSense(devices=0)).open()
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(SourceUnavailable, match="pyrealsense2 is not installed: pip install pyrealsense2"):
        RealSenseSource().open()


# ------------------------------------------------------------------ landmark streams, specs


def _landmarks(n: int = 6) -> list[LandmarkFrame]:
    rng = np.random.default_rng(1)
    k = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    frames = [
        LandmarkFrame(i / 50, rng.normal(size=(21, 3)), rng.normal(size=(21, 3)), intrinsics=k,
                      image_size=(640, 480), index=i)
        for i in range(n)
    ]
    frames[2] = LandmarkFrame.missing(2 / 50, index=2, image_size=(640, 480))
    return frames


def test_landmark_stream_source(tmp_path: Path) -> None:
    frames = _landmarks()
    path = write_landmark_stream(tmp_path / "lm.h5", frames)  # no fps recorded: estimated
    with LandmarkStreamSource(path) as source:
        assert isinstance(source, LandmarkSource) and source.kind == "landmarks" and len(source) == 6
        assert source.fps == pytest.approx(50.0)
        assert source.intrinsics[0, 0] == 500.0
        replay = list(source)
    assert [f.valid for f in replay] == [f.valid for f in frames]
    np.testing.assert_array_equal(replay[1].world, frames[1].world)
    with LandmarkStreamSource(path, realtime=True) as paced:
        start = time.monotonic()
        list(paced)
        assert time.monotonic() - start >= 5 / 50 - 0.01


def test_open_source_specs(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "clip.avi", n=3)
    stream = write_landmark_stream(tmp_path / "lm.h5", _landmarks(3), fps=50.0)
    with open_source(f"video:{video}") as source:
        assert isinstance(source, VideoFileSource) and source.is_open and len(list(source)) == 3
    with open_source(str(video)) as source:  # a bare path
        assert isinstance(source, VideoFileSource)
    with open_source(f"keypoints:{stream}") as source:
        assert isinstance(source, LandmarkStreamSource) and source.fps == 50.0
    with open_source(str(stream)) as source:
        assert isinstance(source, LandmarkStreamSource)
    assert isinstance(make_source("webcam"), WebcamSource) and make_source("webcam:3").index == 3
    assert isinstance(make_source("record3d:1"), Record3DSource) and make_source("record3d:1").device_index == 1
    assert make_source("realsense:8312").serial == "8312" and make_source("realsense").serial is None
    with pytest.raises(ValueError, match="not an integer"):
        make_source("webcam:front")
    with pytest.raises(ValueError, match="needs its argument"):
        make_source("video:")
    with pytest.raises(ValueError, match="unknown source 'kinect'.*webcam"):
        make_source("kinect")
    assert {"webcam[:N]", "video:PATH", "record3d[:N]", "realsense[:SERIAL]", "keypoints:PATH"} <= set(
        registered_sources()
    )


def test_register_source_hook() -> None:
    class Constant(LandmarkSource):
        def __init__(self, n: int) -> None:
            super().__init__()
            self.n = n

        def _open(self) -> None:
            self.left = self.n

        def _read(self) -> LandmarkFrame | None:
            if self.left == 0:
                return None
            self.left -= 1
            return LandmarkFrame.missing(float(self.n - self.left))

        def _close(self) -> None:
            pass

    register_source("constant_test", lambda arg: Constant(int(arg or 2)), "constant_test[:N]", "a test")
    try:
        with open_source("constant_test:4") as source:
            assert len(list(source)) == 4
        with pytest.raises(ValueError, match="already registered"):
            register_source("constant_test", lambda arg: Constant(1))
        with pytest.raises(ValueError, match="plain word"):
            register_source("bad prefix", lambda arg: Constant(1))
    finally:
        from manyhands.perception import sources

        sources._REGISTRY.pop("constant_test", None)
