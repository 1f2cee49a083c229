"""Camera calibration for the real setup: intrinsics, and the camera's pose on the table from a ChArUco board.

The extrinsics are the camera-to-world transform ``camera_to_world`` (4 x 4): a
point ``p_c`` in the camera frame (OpenCV: x right, y down, z forward) is
``R @ p_c + t`` in the world frame, the simulator's table frame (z up, the table
top is z = 0). They are measured once with a printed ChArUco board lying flat on
the table: OpenCV finds the board's corners in one RGB image taken with known
intrinsics, ``board.matchImagePoints`` pairs them with the board's own
coordinates and ``cv2.solvePnP`` gives the board's pose in the camera. Where the
board lies in the world (``world_from_board``) defaults to its centre at the
world origin, its columns along +x and its face up.

A calibration is saved as JSON (:func:`save_calibration`) and checked where it
is loaded (:func:`load_calibration`): a missing field, a wrong shape, a
non-rotation or a non-finite number is one :class:`~manyhands.errors.UserError`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError

CALIBRATION_FORMAT = "manyhands-camera-calibration"
CALIBRATION_VERSION = 1
# Fewer ChArUco corners than this give no trustworthy pose (solvePnP needs 4; a few more catch a bad match).
MIN_CORNERS = 6
# A rotation in a file must be orthonormal to this tolerance (JSON keeps 17 digits, so a real one is ~1e-15).
ROTATION_TOLERANCE = 1e-4


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera: image size (px), focal lengths and principal point (px, OpenCV convention), distortion."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()  # OpenCV's (k1, k2, p1, p2[, k3...]); empty: none

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise UserError(f"camera intrinsics: {name} must be a positive whole number of pixels, got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(value):
                raise UserError(f"camera intrinsics: {name} must be a finite number, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise UserError(f"camera intrinsics: fx and fy must be positive, got {self.fx} and {self.fy}")
        if not all(isinstance(d, (int, float)) and math.isfinite(d) for d in self.distortion) \
                or len(self.distortion) not in (0, 4, 5, 8, 12, 14):
            raise UserError("camera intrinsics: distortion must be 0, 4, 5, 8, 12 or 14 finite numbers "
                            f"(OpenCV's order), got {list(self.distortion)!r}")

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """Distortion coefficients as OpenCV takes them (zeros where none)."""
        return np.asarray(self.distortion if self.distortion else (0.0,) * 5, dtype=float)

    @classmethod
    def from_matrix(cls, matrix: Any, width: int, height: int, distortion=()) -> CameraIntrinsics:
        """Intrinsics from a 3 x 3 K and the image size."""
        k = np.asarray(matrix, dtype=float)
        if k.shape != (3, 3):
            raise UserError(f"camera intrinsics: K must be 3 x 3, got shape {k.shape}")
        return cls(int(width), int(height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                   tuple(float(d) for d in distortion))

    @classmethod
    def from_fov(cls, width: int, height: int, fovy_deg: float) -> CameraIntrinsics:
        """An ideal camera (square pixels, centred principal point) with a vertical field of view."""
        f = 0.5 * height / math.tan(math.radians(0.5 * fovy_deg))
        # Pixel centres at whole numbers (OpenCV): the image centre is at (W - 1) / 2.
        return cls(int(width), int(height), f, f, 0.5 * (width - 1), 0.5 * (height - 1))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy, "distortion": list(self.distortion)}

    @classmethod
    def from_dict(cls, data: Any, what: str = "intrinsics") -> CameraIntrinsics:
        """Intrinsics from :meth:`to_dict`'s form; a missing or wrong field is one UserError."""
        if not isinstance(data, dict):
            raise UserError(f"{what} must be an object with width, height, fx, fy, cx, cy")
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise UserError(f"{what} lacks {', '.join(missing)}")
        dist = data.get("distortion", [])
        if not isinstance(dist, list):
            raise UserError(f"{what}: distortion must be a list of numbers")
        for k in ("width", "height"):
            if not isinstance(data[k], int) or isinstance(data[k], bool):
                raise UserError(f"{what}: {k} must be a whole number of pixels, got {data[k]!r}")
        return cls(data["width"], data["height"], data["fx"], data["fy"], data["cx"], data["cy"], tuple(dist))


def check_transform(matrix: Any, what: str) -> np.ndarray:
    """A 4 x 4 rigid transform (finite, orthonormal rotation, last row 0 0 0 1), or one UserError."""
    try:
        t = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{what} must be a 4 x 4 matrix of numbers") from exc
    if t.shape != (4, 4):
        raise UserError(f"{what} must be a 4 x 4 matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise UserError(f"{what} has non-finite entries")
    rot = t[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=ROTATION_TOLERANCE) or np.linalg.det(rot) < 0:
        raise UserError(f"{what}: the upper-left 3 x 3 is not a rotation")
    if not np.allclose(t[3], (0.0, 0.0, 0.0, 1.0)):
        raise UserError(f"{what}: the last row must be 0 0 0 1")
    return t


def rigid(rot: np.ndarray, pos: Any) -> np.ndarray:
    """The 4 x 4 transform with rotation ``rot`` and translation ``pos``."""
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos
    return t


def invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4 x 4 transform."""
    rot = transform[:3, :3]
    return rigid(rot.T, -rot.T @ transform[:3, 3])


# ------------------------------------------------------------------------------------ board


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: squares (columns x rows), square and marker side (m, as printed), ArUco dictionary.

    The default fits an A4 sheet (245 x 175 mm). Boards printed by OpenCV < 4.6 or
    calib.io with an even number of rows need ``legacy`` (OpenCV's ``setLegacyPattern``).
    """

    squares_x: int = 7
    squares_y: int = 5
    square: float = 0.035
    marker: float = 0.026
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.squares_x, int) and isinstance(self.squares_y, int)
                and self.squares_x >= 3 and self.squares_y >= 3):
            raise UserError(f"board: needs at least 3 x 3 squares, got {self.squares_x!r} x {self.squares_y!r}")
        if not (isinstance(self.square, (int, float)) and isinstance(self.marker, (int, float))
                and 0 < self.marker < self.square < 1.0):
            raise UserError(f"board: need 0 < marker < square < 1 m, got marker {self.marker!r}, "
                            f"square {self.square!r}")
        import cv2

        if not isinstance(self.dictionary, str) or not self.dictionary.startswith("DICT_") \
                or not hasattr(cv2.aruco, self.dictionary):
            raise UserError(f"board: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")

    @property
    def size(self) -> tuple[float, float]:
        """Board width and height (m)."""
        return self.squares_x * self.square, self.squares_y * self.square

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2

        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, dictionary)
        if self.legacy:
            board.setLegacyPattern(True)
        n_markers = (self.squares_x * self.squares_y) // 2
        if n_markers > dictionary.bytesList.shape[0]:
            raise UserError(f"board: {n_markers} markers do not fit {self.dictionary}")
        return board

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"squares_x": self.squares_x, "squares_y": self.squares_y, "square": self.square,
                "marker": self.marker, "dictionary": self.dictionary, "legacy": self.legacy}

    @classmethod
    def from_dict(cls, data: Any) -> CharucoBoardSpec:
        """A board from :meth:`to_dict`'s form."""
        if not isinstance(data, dict):
            raise UserError("board must be an object (squares_x, squares_y, square, marker, dictionary)")
        unknown = set(data) - set(cls().to_dict())
        if unknown:
            raise UserError(f"board: unknown fields {', '.join(sorted(unknown))}")
        return cls(**data)

    def default_world_from_board(self) -> np.ndarray:
        """The board flat on the table, its centre at the world origin, columns along +x, printed face up."""
        # OpenCV's board frame: origin at the top-left corner, x along the columns, y down the rows,
        # z into the board. Face up on the table, its z points down: flip y and z.
        w, h = self.size
        return rigid(np.diag([1.0, -1.0, -1.0]), (-0.5 * w, 0.5 * h, 0.0))


def board_image(spec: CharucoBoardSpec, dpi: float = 300.0, margin_m: float = 0.01) -> np.ndarray:
    """The board as a grey image to print at ``dpi`` (100 % scale) with a white margin."""
    if not (isinstance(dpi, (int, float)) and 30 <= dpi <= 2400):
        raise UserError(f"board: dpi must be between 30 and 2400, got {dpi!r}")
    px_per_m = dpi / 0.0254
    w, h = spec.size
    margin = round(margin_m * px_per_m)
    size = (round(w * px_per_m) + 2 * margin, round(h * px_per_m) + 2 * margin)
    return spec.cv_board().generateImage(size, marginSize=margin, borderBits=1)


@dataclass(frozen=True)
class BoardDetection:
    """The board's pose in the camera from one image, and how well it fits."""

    camera_from_board: np.ndarray  # 4 x 4: board point -> camera frame
    corners: int  # ChArUco corners used
    reprojection_error_px: float  # RMS


def detect_board(image: np.ndarray, intrinsics: CameraIntrinsics, spec: CharucoBoardSpec) -> BoardDetection:
    """Find the ChArUco board in an RGB (or grey) image and solve its pose; UserError if it is not seen."""
    import cv2

    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)) or img.dtype != np.uint8:
        raise UserError(f"board image must be an (H, W) or (H, W, 3) uint8 image, got {img.dtype} {img.shape}")
    if (img.shape[1], img.shape[0]) != (intrinsics.width, intrinsics.height):
        raise UserError(f"board image is {img.shape[1]} x {img.shape[0]} px but the intrinsics are for "
                        f"{intrinsics.width} x {intrinsics.height}")
    gray = img if img.ndim == 2 else cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    board = spec.cv_board()
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    n = 0 if ids is None else len(ids)
    if n < MIN_CORNERS:
        markers = 0 if marker_ids is None else len(marker_ids)
        hint = " (an even-row board printed by OpenCV < 4.6 or calib.io needs legacy)" if markers >= 4 else ""
        raise UserError(f"board not found: {n} ChArUco corners and {markers} markers seen, need {MIN_CORNERS} "
                        f"corners{hint}")
    obj, pts = board.matchImagePoints(corners, ids)
    k, dist = intrinsics.matrix, intrinsics.dist_coeffs
    # IPPE is made for planar targets (no ambiguity-prone iterative start); LM then polishes it.
    ok, rvec, tvec = cv2.solvePnP(obj, pts, k, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise UserError("board found but its pose could not be solved (are the intrinsics right?)")
    rvec, tvec = cv2.solvePnPRefineLM(obj, pts, k, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
    error = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pts.reshape(-1, 2)) ** 2, axis=1))))
    return BoardDetection(rigid(cv2.Rodrigues(rvec)[0], tvec.ravel()), n, error)


# ------------------------------------------------------------------------------------ calibration


@dataclass
class CameraCalibration:
    """A camera's intrinsics and its pose in the world (``camera_to_world``, 4 x 4)."""

    intrinsics: CameraIntrinsics
    camera_to_world: np.ndarray
    board: CharucoBoardSpec | None = None
    reprojection_error_px: float | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.camera_to_world = check_transform(self.camera_to_world, "camera_to_world")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "intrinsics": self.intrinsics.to_dict(),
            "camera_to_world": self.camera_to_world.tolist(),
            "board": self.board.to_dict() if self.board else None,
            "reprojection_error_px": self.reprojection_error_px,
            "extra": self.extra,
        }


def calibrate_from_board(
    image: np.ndarray,
    intrinsics: CameraIntrinsics,
    spec: CharucoBoardSpec = CharucoBoardSpec(),
    world_from_board: np.ndarray | None = None,
) -> CameraCalibration:
    """The camera's pose in the world from one image of the board lying on the table."""
    world_from_board = spec.default_world_from_board() if world_from_board is None else \
        check_transform(world_from_board, "world_from_board")
    found = detect_board(image, intrinsics, spec)
    camera_to_world = world_from_board @ invert(found.camera_from_board)
    return CameraCalibration(intrinsics, camera_to_world, spec, found.reprojection_error_px,
                             {"corners": found.corners})


def save_calibration(path: str | Path, calibration: CameraCalibration) -> Path:
    """Write a calibration JSON (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(calibration.to_dict(), indent=2) + "\n")
    return path


def load_calibration(path: str | Path) -> CameraCalibration:
    """Read and check a calibration JSON; anything wrong in it is one UserError naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from exc
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not a text file") from exc
    try:
        return calibration_from_dict(data)
    except UserError as exc:
        raise UserError(f"{path}: {exc}") from exc


def calibration_from_dict(data: Any) -> CameraCalibration:
    """A calibration from :meth:`CameraCalibration.to_dict`'s form, checked field by field."""
    if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
        raise UserError(f"not a camera calibration (expected \"format\": \"{CALIBRATION_FORMAT}\")")
    if data.get("version") != CALIBRATION_VERSION:
        raise UserError(f"calibration version {data.get('version')!r} is not {CALIBRATION_VERSION}")
    for key in ("intrinsics", "camera_to_world"):
        if key not in data:
            raise UserError(f"calibration lacks {key}")
    error = data.get("reprojection_error_px")
    if error is not None and not (isinstance(error, (int, float)) and math.isfinite(error) and error >= 0):
        raise UserError(f"reprojection_error_px must be a number >= 0, got {error!r}")
    extra = data.get("extra") or {}
    if not isinstance(extra, dict):
        raise UserError("extra must be an object")
    board = data.get("board")
    return CameraCalibration(
        CameraIntrinsics.from_dict(data["intrinsics"]),
        check_transform(data["camera_to_world"], "camera_to_world"),
        CharucoBoardSpec.from_dict(board) if board is not None else None,
        None if error is None else float(error),
        extra,
    )
