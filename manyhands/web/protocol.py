"""What travels over the browser console's websockets, and the checks every message goes through.

Camera page -> server, binary, one message per frame::

    offset  size  field
    0       4     magic b"MHF1"
    4       4     seq, uint32 little-endian (the page's frame counter)
    8       8     capture time, float64 ms since the Unix epoch on the *server's* clock
                  (the page estimates the offset from ping/pong round trips)
    16      2     width, uint16 (of the encoded image)
    18      2     height, uint16
    20      ...   the image, JPEG

Camera page -> server, text (JSON): ``{"type": "ping", "t": <page ms>}`` (answered
by ``{"type": "pong", "t": ..., "server": <server ms>}``) and ``{"type": "hello", ...}``.
Server -> camera page: ``ack`` (seq and capture-to-sim latency of each frame the
pipeline used), ``busy``, ``welcome``.

Operator page <-> server, text (JSON): ``scene`` once per scene (the geoms, from
:func:`scene_description`), ``state`` per pipeline frame (body poses from
:func:`body_poses`, the status, the landmarks), each followed by the camera JPEG
as a binary message; the page sends ``command``, ``configure`` and ``stats``.

Everything that arrives is checked here before it is used: a message that is too
big, too small, of the wrong magic or size, not JSON, nested too deep or
carrying NaN / Infinity raises :class:`BadMessage`, which the server logs and
drops. Numbers a page reports go through :func:`bounded` (finite and in a sane
range, or dropped). A frame's capture time is the page's estimate of the
server's clock: it is used for the latency figure only, and a frame whose
capture time is outside :func:`capture_time_ok`'s window is dropped; the
detector's timestamps come from the server's own monotonic clock.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

FRAME_MAGIC = b"MHF1"
FRAME_HEADER = struct.Struct("<4sIdHH")
MAX_FRAME_BYTES = 2_000_000  # a 1920x1080 JPEG at high quality is well under this
MAX_TEXT_BYTES = 4_096
MAX_JSON_DEPTH = 8  # the deepest message the pages send is 1 level; json.loads recurses once per level
CAPTURE_AHEAD_MS = 10_000.0  # a capture time this far past the server's now is not a clock estimate
CAPTURE_BEHIND_MS = 60_000.0  # nor one this far before it (no frame waits a minute and still matters)
MIN_SIDE, MAX_WIDTH, MAX_HEIGHT = 64, 1920, 1920
COMMANDS = ("start", "reset", "save", "discard", "recalibrate")


class BadMessage(ValueError):
    """A websocket message that breaks the protocol; it is dropped (and logged), never fatal."""


@dataclass(frozen=True)
class FrameMessage:
    """One camera frame as received: still JPEG-encoded (decoding happens on the pipeline's thread)."""

    seq: int
    capture_ms: float  # server clock
    width: int
    height: int
    jpeg: bytes
    received_ms: float = 0.0  # server clock, set by the server


def encode_frame(seq: int, capture_ms: float, width: int, height: int, jpeg: bytes) -> bytes:
    """The binary message the camera page sends (used by tests and the benchmark's own checks)."""
    return FRAME_HEADER.pack(FRAME_MAGIC, seq & 0xFFFFFFFF, capture_ms, width, height) + jpeg


def parse_frame(data: bytes, received_ms: float = 0.0) -> FrameMessage:
    """Check and split one binary frame message; raises BadMessage."""
    if len(data) > MAX_FRAME_BYTES:
        raise BadMessage(f"frame of {len(data)} bytes is over the {MAX_FRAME_BYTES} byte limit")
    if len(data) < FRAME_HEADER.size + 4:
        raise BadMessage(f"frame of {len(data)} bytes is too short")
    magic, seq, capture_ms, width, height = FRAME_HEADER.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise BadMessage("not a frame message (bad magic)")
    if not (MIN_SIDE <= width <= MAX_WIDTH and MIN_SIDE <= height <= MAX_HEIGHT):
        raise BadMessage(f"frame size {width}x{height} is outside {MIN_SIDE}..{MAX_WIDTH}x{MAX_HEIGHT}")
    if not np.isfinite(capture_ms):
        raise BadMessage("capture time is not a number")
    jpeg = bytes(data[FRAME_HEADER.size:])
    if jpeg[:2] != b"\xff\xd8":
        raise BadMessage("frame payload is not a JPEG")
    return FrameMessage(int(seq), float(capture_ms), int(width), int(height), jpeg, received_ms)


def decode_jpeg(message: FrameMessage) -> np.ndarray:
    """The frame's RGB image (H, W, 3) uint8; raises BadMessage if it does not decode to the stated size."""
    import cv2

    # The JPEG's own size is read before decoding: a small file may declare a huge image (a decode bomb).
    declared = jpeg_size(message.jpeg)
    if declared is None:
        raise BadMessage("frame payload does not decode as a JPEG (no frame header)")
    if declared != (message.width, message.height):
        raise BadMessage(f"JPEG is {declared[0]}x{declared[1]}, header says {message.width}x{message.height}")
    bgr = cv2.imdecode(np.frombuffer(message.jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BadMessage("frame payload does not decode as a JPEG")
    if bgr.shape[1] != message.width or bgr.shape[0] != message.height:
        raise BadMessage(f"JPEG is {bgr.shape[1]}x{bgr.shape[0]}, header says {message.width}x{message.height}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # six times faster than a reversed-axis copy


def capture_time_ok(capture_ms: float, now_ms: float) -> bool:
    """Whether a frame's capture time (ms, server clock) is within the window around the server's ``now_ms``."""
    return now_ms - CAPTURE_BEHIND_MS <= capture_ms <= now_ms + CAPTURE_AHEAD_MS


def bounded(value: Any, low: float, high: float) -> float | None:
    """``value`` as a float if it is a finite number (not a bool) within ``low..high``, else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:  # an int too big for a float
        return None
    return number if np.isfinite(number) and low <= number <= high else None


def nests_deeper(text: str, limit: int) -> bool:
    """Whether brackets outside strings in ``text`` nest deeper than ``limit`` (a scan, no parsing)."""
    if text.count("[") + text.count("{") <= limit:  # the common case: too few brackets to nest too deep
        return False
    depth = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                return True
        elif ch in "]}":
            depth -= 1
    return False


def _no_constant(name: str) -> Any:
    raise BadMessage(f"text message carries {name}, which is not a JSON number")


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame kinds (not DHT, JPG, DAC)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame segment, read without decoding; None if there is none."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before them
            return None
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _SOF_MARKERS:
            if i + 9 > n or length < 7:
                return None
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + length
    return None


def parse_text(data: str) -> dict[str, Any]:
    """Check one JSON text message (a dict with a string ``type``); raises BadMessage."""
    if len(data) > MAX_TEXT_BYTES:
        raise BadMessage(f"text message of {len(data)} characters is over the limit")
    # json.loads recurses once per level: a deep message would raise RecursionError, so the depth is
    # checked first, on the text.
    if nests_deeper(data, MAX_JSON_DEPTH):
        raise BadMessage(f"text message nests deeper than {MAX_JSON_DEPTH} levels")
    try:
        message = json.loads(data, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:  # RecursionError: a backstop, the depth check comes first
        raise BadMessage(f"text message is not JSON: {exc}") from exc
    if not isinstance(message, dict) or not isinstance(message.get("type"), str):
        raise BadMessage("text message is not an object with a 'type'")
    return message


# ----------------------------------------------------------------- the scene for three.js
_GEOM_TYPES = {0: "plane", 2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box", 7: "mesh"}
MAX_MESH_VERTICES = 200_000  # a scene with bigger meshes shows them as their bounding boxes


def scene_description(model, visible_groups: tuple[int, ...] = (0, 1, 2)) -> dict[str, Any]:
    """The visible geoms of a MuJoCo model (type, size, colour, body, pose in the body) and a start camera.

    Sent once per scene; after it, :func:`body_poses` is all the page needs each
    frame. Geoms in groups outside ``visible_groups`` (collision geoms by
    MuJoCo convention) are left out, as MuJoCo's viewer leaves them out.
    """
    import mujoco

    geoms = []
    meshes: dict[int, dict[str, list]] = {}
    total_vertices = 0
    for g in range(model.ngeom):
        kind = _GEOM_TYPES.get(int(model.geom_type[g]))
        if kind is None or int(model.geom_group[g]) not in visible_groups or model.geom_rgba[g, 3] == 0:
            continue
        geom = {
            "type": kind,
            "body": int(model.geom_bodyid[g]),
            "size": np.round(model.geom_size[g], 5).tolist(),
            "rgba": np.round(_geom_rgba(model, g), 3).tolist(),
            "pos": np.round(model.geom_pos[g], 5).tolist(),
            "quat": np.round(model.geom_quat[g], 5).tolist(),
        }
        if kind == "mesh":
            mesh_id = int(model.geom_dataid[g])
            nvert = int(model.mesh_vertnum[mesh_id])
            if mesh_id not in meshes and total_vertices + nvert <= MAX_MESH_VERTICES:
                v0, f0 = int(model.mesh_vertadr[mesh_id]), int(model.mesh_faceadr[mesh_id])
                nface = int(model.mesh_facenum[mesh_id])
                meshes[mesh_id] = {
                    "vertices": np.round(model.mesh_vert[v0:v0 + nvert], 5).ravel().tolist(),
                    "faces": model.mesh_face[f0:f0 + nface].ravel().tolist(),
                }
                total_vertices += nvert
            if mesh_id in meshes:
                geom["mesh"] = mesh_id
            else:  # too big to send: its axis-aligned box in the geom frame
                geom["type"] = "box"
                geom["size"] = np.round(model.geom_aabb[g, 3:], 5).tolist()
                geom["pos"] = np.round(model.geom_pos[g] + _rotate(model.geom_quat[g], model.geom_aabb[g, :3]),
                                       5).tolist()
        geoms.append(geom)
    camera = _start_camera(model, mujoco)
    return {"type": "scene", "nbody": int(model.nbody), "geoms": geoms,
            "meshes": {str(k): v for k, v in meshes.items()}, "camera": camera}


def body_poses(data) -> list[float]:
    """Every body's world position and quaternion (w, x, y, z), flattened (nbody * 7), rounded for the wire."""
    poses = np.concatenate([data.xpos, data.xquat], axis=1)
    return np.round(poses, 4).ravel().tolist()


def _geom_rgba(model, g: int) -> np.ndarray:
    # A geom with a material takes its colour from the material unless it sets its own.
    mat = int(model.geom_matid[g])
    rgba = model.geom_rgba[g]
    if mat >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
        return model.mat_rgba[mat]
    return rgba


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = quat
    q = np.array([x, y, z])
    return v + 2.0 * np.cross(q, np.cross(q, v) + w * v)


def _start_camera(model, mujoco) -> dict[str, list[float]]:
    """The operator camera's position and look-at point if the scene has one, else a view of the whole scene."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "operator")
    if cam >= 0 and int(model.cam_bodyid[cam]) == 0:
        pos = np.asarray(model.cam_pos[cam], dtype=float)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.cam_quat[cam])
        forward = -rot.reshape(3, 3)[:, 2]  # MuJoCo cameras look along their -z
        target = pos + forward * max(float(np.linalg.norm(pos - model.stat.center)), 0.5)
        fovy = float(model.cam_fovy[cam])
    else:
        target = np.asarray(model.stat.center, dtype=float)
        pos = target + np.array([0.0, -1.5, 1.0]) * max(float(model.stat.extent), 0.5)
        fovy = 45.0
    return {"pos": np.round(pos, 4).tolist(), "target": np.round(target, 4).tolist(), "fovy": fovy}
