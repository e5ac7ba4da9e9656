"""Calibration boards: a parsed board spec, detection with sub-pixel refinement, and corner residuals.

Corner refinement uses a ``cornerSubPix`` window scaled to the imaged square size (docs/calibration.md
3.3): a fixed 11 x 11 window takes in neighbouring corners on small, foreshortened squares and makes good
views look bad. Residuals are kept per corner, so single bad corners are found instead of whole views being
thrown away.

Board frame (both kinds, OpenCV's ChArUco convention and ``simulators.world.CalibrationBoard``'s): origin at
the outer corner of the first square, x along the rows of squares, y down the columns, z = x cross y (into
the board as seen by a camera looking at its printed face), millimetres; the first inner corner sits at
(square, square, 0). Chessboards are printed with a dark first square.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from station.errors import CalibrationError, InputError
from station.geometry import FloatArray

Image = NDArray[np.uint8]

BOARD_FORMAT = (
    "chessboard:COLSxROWS:SQUARE_MM (inner corners, e.g. chessboard:9x6:25) or "
    "charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT] (squares, e.g. charuco:11x8:15:11:DICT_5X5_100)"
)
DEFAULT_CHARUCO_DICT = "DICT_5X5_100"
# cornerSubPix half-window = 30 % of the smallest imaged square side (docs 3.3 says about 40 %; on the
# OpenCV pairs 0.4 gives 11 px windows that pull edge corners of right05 and right13 off by 3-5 px)
SUBPIX_WINDOW_FRACTION = 0.3
SUBPIX_WINDOW_MIN_PX = 2
SUBPIX_WINDOW_MAX_PX = 11
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
CHARUCO_MIN_CORNERS = 6


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board. ``cols`` x ``rows`` are inner corners for a chessboard, squares for
    a ChArUco board (OpenCV's conventions for each)."""

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = DEFAULT_CHARUCO_DICT

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(columns, rows) of the corner grid the detector reports."""
        if self.kind == "chessboard":
            return self.cols, self.rows
        return self.cols - 1, self.rows - 1

    @property
    def corner_count(self) -> int:
        c, r = self.corner_grid
        return c * r

    def object_points(self) -> FloatArray:
        """All corners in the board frame (mm), in corner-id order (row-major)."""
        c, r = self.corner_grid
        gx, gy = np.meshgrid(np.arange(c, dtype=np.float64), np.arange(r, dtype=np.float64))
        pts = np.column_stack([gx.ravel() + 1.0, gy.ravel() + 1.0, np.zeros(c * r)]) * self.square_mm
        return pts

    def outline_mm(self) -> FloatArray:
        """The printed board's outer rectangle (4 x 3, board frame): what must be visible in an image."""
        c, r = self.corner_grid
        x1, y1 = (c + 1) * self.square_mm, (r + 1) * self.square_mm
        return np.array([[0.0, 0.0, 0.0], [x1, 0.0, 0.0], [x1, y1, 0.0], [0.0, y1, 0.0]])

    def centre_mm(self) -> FloatArray:
        out: FloatArray = self.object_points().mean(axis=0)
        return out

    def describe(self) -> str:
        base = f"{self.kind}:{self.cols}x{self.rows}:{self.square_mm:g}"
        return base if self.kind == "chessboard" else f"{base}:{self.marker_mm:g}:{self.dictionary}"

    def to_dict(self) -> dict[str, Any]:
        return {
            "spec": self.describe(),
            "kind": self.kind,
            "cols": self.cols,
            "rows": self.rows,
            "square_mm": self.square_mm,
            "marker_mm": self.marker_mm,
            "dictionary": self.dictionary,
        }

    # -- ChArUco helpers (OpenCV objects are built on demand: they are not picklable)
    def charuco_board(self) -> Any:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, d)


def parse_board(text: str) -> BoardSpec:
    """Parse ``--board`` text; a malformed one raises ``InputError`` naming the expected format."""
    parts = text.strip().split(":")
    kind = parts[0].lower() if parts else ""
    grid = re.fullmatch(r"(\d+)[xX](\d+)", parts[1]) if len(parts) > 1 else None

    def bad(why: str) -> InputError:
        return InputError(f"board '{text}': {why}; expected {BOARD_FORMAT}", detail={"board": text})

    if kind not in ("chessboard", "charuco"):
        raise bad("unknown board kind")
    if grid is None:
        raise bad("COLSxROWS missing or malformed")
    cols, rows = int(grid.group(1)), int(grid.group(2))
    try:
        square = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else 0.0
    except (IndexError, ValueError) as exc:
        raise bad("square (and for ChArUco marker) size missing or not a number") from exc
    if square <= 0 or (kind == "charuco" and not 0 < marker < square):
        raise bad("sizes must be positive and the marker smaller than the square")
    if kind == "chessboard":
        if len(parts) != 3:
            raise bad("a chessboard takes exactly three fields")
        if cols < 3 or rows < 3:
            raise bad("a chessboard needs at least 3 x 3 inner corners")
        return BoardSpec("chessboard", cols, rows, square)
    dictionary = parts[4].upper() if len(parts) > 4 else DEFAULT_CHARUCO_DICT
    if not dictionary.startswith("DICT_"):
        dictionary = "DICT_" + dictionary
    if not hasattr(cv2.aruco, dictionary):
        raise bad(f"unknown ArUco dictionary {dictionary}")
    if cols < 3 or rows < 3 or len(parts) > 5:
        raise bad("a ChArUco board needs at least 3 x 3 squares and at most five fields")
    return BoardSpec("charuco", cols, rows, square, marker, dictionary)


# ------------------------------------------------------------------------------------------------ detection


@dataclass(frozen=True)
class BoardView:
    """The corners found in one image. ``ids`` index ``BoardSpec.object_points()``."""

    name: str
    image_size_px: tuple[int, int]
    corners_px: FloatArray
    ids: NDArray[np.int64]
    subpix_half_window_px: int
    min_square_px: float
    meta: dict[str, Any] = field(default_factory=dict)

    def object_points(self, board: BoardSpec) -> FloatArray:
        out: FloatArray = board.object_points()[self.ids]
        return out

    @property
    def complete(self) -> bool:
        return bool(self.meta.get("complete", False))


def _as_gray(image: NDArray[Any]) -> Image:
    if image.ndim == 3:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    return np.asarray(image, dtype=np.uint8)


def min_square_side_px(corners_px: FloatArray, ids: NDArray[np.int64], grid: tuple[int, int]) -> float:
    """Smallest distance between grid-neighbour corners: the imaged square side that limits the window."""
    cols, _ = grid
    lookup = {int(i): k for k, i in enumerate(ids)}
    sides = []
    for k, i in enumerate(ids):
        i = int(i)
        for j in (i + 1 if (i + 1) % cols else -1, i + cols):
            if j in lookup:
                sides.append(float(np.linalg.norm(corners_px[lookup[j]] - corners_px[k])))
    return min(sides) if sides else 0.0


def subpix_half_window(min_square_px: float, board: BoardSpec | None = None) -> int:
    """``cornerSubPix`` half-window (px) for the smallest imaged square side.

    On a ChArUco board the markers' black borders sit (square - marker) / 2 from each corner, so the
    window also stays inside that gap or the marker edges pull the corner.
    """
    limit = SUBPIX_WINDOW_FRACTION * min_square_px
    if board is not None and board.kind == "charuco":
        gap_px = 0.5 * (board.square_mm - board.marker_mm) / board.square_mm * min_square_px
        limit = min(limit, 0.8 * gap_px)
    w = round(limit)
    return int(np.clip(w, SUBPIX_WINDOW_MIN_PX, SUBPIX_WINDOW_MAX_PX))


def _refine(gray: Image, corners: FloatArray, half_window: int) -> FloatArray:
    pts = corners.reshape(-1, 1, 2).astype(np.float32)
    cv2.cornerSubPix(gray, pts, (half_window, half_window), (-1, -1), SUBPIX_CRITERIA)
    return pts.reshape(-1, 2).astype(np.float64)


def _canonical_chessboard_order(gray: Image, corners: FloatArray, grid: tuple[int, int]) -> FloatArray:
    """Undo the detector's 180-degree ambiguity with the square colours, so every view of the same board
    numbers its corners the same way (a flipped view would poison a hand-eye solve).

    Convention: the square bounded by corners 0, 1, cols, cols+1 is dark. It only decides when the grid
    has an odd corner sum (then the first and last squares differ in colour); otherwise the order is kept.
    """
    cols, rows = grid
    if (cols + rows) % 2 == 0:
        return corners
    grid_pts = corners.reshape(rows, cols, 2)

    def cell_value(g: FloatArray) -> float:
        centre = g[:2, :2].reshape(4, 2).mean(axis=0)
        x, y = round(centre[0]), round(centre[1])
        h, w = gray.shape
        return float(gray[min(max(y, 0), h - 1), min(max(x, 0), w - 1)])

    first = cell_value(grid_pts)
    last = cell_value(grid_pts[::-1, ::-1])
    return corners[::-1].copy() if first > last else corners


def _detect_chessboard(gray: Image, board: BoardSpec) -> FloatArray | None:
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    grid = board.corner_grid
    ok, found = cv2.findChessboardCorners(gray, grid, flags=flags)
    if ok:
        return np.asarray(found, dtype=np.float64).reshape(-1, 2)
    big = cv2.resize(gray, None, fx=2.0, fy=2.0, interpolation=cv2.INTER_LINEAR)
    ok, found = cv2.findChessboardCorners(big, grid, flags=flags)
    if ok:
        # 2x image: pixel centres map as x = (X + 0.5) / 2 - 0.5
        return (np.asarray(found, dtype=np.float64).reshape(-1, 2) + 0.5) / 2.0 - 0.5
    return None


def _detect_charuco(gray: Image, board: BoardSpec) -> tuple[FloatArray, NDArray[np.int64]] | None:
    detector = cv2.aruco.CharucoDetector(board.charuco_board())
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < CHARUCO_MIN_CORNERS:
        return None
    order = np.argsort(np.asarray(ids).ravel())
    return (
        np.asarray(corners, dtype=np.float64).reshape(-1, 2)[order],
        np.asarray(ids, dtype=np.int64).ravel()[order],
    )


def detect_board(image: NDArray[Any], board: BoardSpec, name: str = "") -> BoardView | None:
    """Find the board's corners (sub-pixel) in one image, or None when the board is not found."""
    gray = _as_gray(image)
    h, w = gray.shape[:2]
    if board.kind == "chessboard":
        found = _detect_chessboard(gray, board)
        if found is None:
            return None
        ids = np.arange(board.corner_count, dtype=np.int64)
        square = min_square_side_px(found, ids, board.corner_grid)
        half = subpix_half_window(square)
        refined = _refine(gray, found, half)
        refined = _canonical_chessboard_order(gray, refined, board.corner_grid)
    else:
        got = _detect_charuco(gray, board)
        if got is None:
            return None
        found, ids = got
        square = min_square_side_px(found, ids, board.corner_grid)
        half = subpix_half_window(square, board)
        refined = _refine(gray, found, half)
    complete = len(ids) == board.corner_count
    return BoardView(name, (w, h), refined, ids, half, square, {"complete": complete})


# ------------------------------------------------------------------------------------------------ residuals


@dataclass(frozen=True)
class ViewResiduals:
    """Reprojection residuals of one view: per corner (px, observed minus projected) and the RMS."""

    name: str
    ids: NDArray[np.int64]
    residuals_px: FloatArray

    @property
    def per_corner_px(self) -> FloatArray:
        out: FloatArray = np.linalg.norm(self.residuals_px, axis=1)
        return out

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residuals_px**2, axis=1))))

    def worst(self, count: int = 3) -> list[dict[str, Any]]:
        order = np.argsort(-self.per_corner_px)[:count]
        return [
            {"view": self.name, "corner": int(self.ids[k]), "error_px": float(self.per_corner_px[k])}
            for k in order
        ]


def view_residuals(
    view: BoardView, board: BoardSpec, K: FloatArray, dist: FloatArray, board2cam: FloatArray
) -> ViewResiduals:
    """Residuals of a view against the board projected through ``board2cam`` and the camera model."""
    rvec, _ = cv2.Rodrigues(np.asarray(board2cam[:3, :3], dtype=np.float64))
    proj, _ = cv2.projectPoints(view.object_points(board), rvec, board2cam[:3, 3], K, dist)
    return ViewResiduals(view.name, view.ids, view.corners_px - proj.reshape(-1, 2))


def solve_board_pose(view: BoardView, board: BoardSpec, K: FloatArray, dist: FloatArray) -> FloatArray:
    """``board2cam`` (4 x 4, mm) from one view by PnP, refined by Levenberg-Marquardt.

    IPPE (planar) and SQPnP both start it and the one that reprojects better wins: on OpenCV 5.1 IPPE
    returns NaN for some noise-free views, and a planar board seen nearly head-on has two close solutions.
    """
    obj = view.object_points(board)
    img = view.corners_px
    best: tuple[float, FloatArray, FloatArray] | None = None
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=flag)
        except cv2.error:
            continue
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        r_ref, t_ref = cv2.solvePnPRefineLM(obj, img, K, dist, rvec.copy(), tvec.copy())
        if np.all(np.isfinite(r_ref)) and np.all(np.isfinite(t_ref)):  # LM can blow up on exact data
            rvec, tvec = r_ref, t_ref
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        err = float(np.sum((proj.reshape(-1, 2) - img) ** 2))
        if best is None or err < best[0]:
            best = (err, np.asarray(rvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64))
    if best is None:
        raise CalibrationError(f"{view.name or 'view'}: no board pose from PnP", detail={"view": view.name})
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(best[1])[0]
    out[:3, 3] = np.asarray(best[2]).ravel()
    return out
