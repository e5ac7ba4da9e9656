"""A small board renderer for the calibration tests, and tests that it draws what it claims.

Every pixel is traced exactly through the camera model (distortion included, supersampled for anti-aliased
edges) onto the board plane and looked up in a board texture, so the true corner positions are known
to a small fraction of a pixel. The station's own code never imports this; the optics renderer of the
simulated cell (``simulators.optics``) replaces it for the whole-cell runs.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from station.calibration.boards import BoardSpec, detect_board, parse_board
from station.geometry import FloatArray, PinholeCamera, StereoRig, invert, make_transform, transform_points

TEXTURE_PX_PER_MM = 8.0
BACKGROUND = 60.0
PAPER = 225.0
INK = 25.0


@lru_cache(maxsize=8)
def _texture(board: BoardSpec) -> tuple[NDArray[np.float32], float, float]:
    """Board texture (grey levels) and the board-frame (mm) position of its top-left pixel centre."""
    s = board.square_mm
    outline = board.outline_mm()
    margin = s  # white paper around the pattern
    x0, y0 = outline[0, 0] - margin, outline[0, 1] - margin
    x1, y1 = outline[2, 0] + margin, outline[2, 1] + margin
    scale = TEXTURE_PX_PER_MM
    w, h = int(np.ceil((x1 - x0) * scale)), int(np.ceil((y1 - y0) * scale))
    if board.kind == "chessboard":
        xs = x0 + (np.arange(w) + 0.5) / scale
        ys = y0 + (np.arange(h) + 0.5) / scale
        gx, gy = np.meshgrid(xs, ys)
        inside = (gx >= outline[0, 0]) & (gx < outline[2, 0]) & (gy >= outline[0, 1]) & (gy < outline[2, 1])
        # the square bounded by corners 0, 1, cols, cols + 1 is dark (the detector's canonical order)
        dark = ((np.floor(gx / s) + np.floor(gy / s)) % 2 == 0) & inside
        tex = np.where(dark, INK, PAPER).astype(np.float32)
    else:
        inner_w = round((outline[2, 0] - outline[0, 0]) * scale)
        inner_h = round((outline[2, 1] - outline[0, 1]) * scale)
        pattern = board.charuco_board().generateImage((inner_w, inner_h), marginSize=0, borderBits=1)
        tex = np.full((h, w), PAPER, np.float32)
        ox, oy = round(margin * scale), round(margin * scale)
        tex[oy : oy + inner_h, ox : ox + inner_w] = INK + (PAPER - INK) * (pattern.astype(np.float32) / 255.0)
    return tex, float(x0 + 0.5 / scale), float(y0 + 0.5 / scale)


@lru_cache(maxsize=8)
def _rays(k: tuple[float, ...], dist: tuple[float, ...], size: tuple[int, int], n: int) -> FloatArray:
    """Normalised ideal coordinates of n x n sub-samples of every pixel (n*n, H, W, 2)."""
    kk, dd = np.array(k).reshape(3, 3), np.array(dist)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)  # iterate to convergence
    w, h = size
    offs = (np.arange(n) + 0.5) / n - 0.5
    out = np.empty((n * n, h, w, 2))
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    for i, (dy, dx) in enumerate((a, b) for a in offs for b in offs):
        pts = np.column_stack([(gx + dx).ravel(), (gy + dy).ravel()])
        norm = cv2.undistortPoints(pts.reshape(-1, 1, 2), kk, dd, None, None, None, crit)
        out[i] = norm.reshape(h, w, 2)
    return out


def render_board(
    board: BoardSpec,
    cam: PinholeCamera,
    board2cam: FloatArray,
    *,
    rng: np.random.Generator | None = None,
    noise_grey: float = 1.5,
    supersample: int = 2,
) -> NDArray[np.uint8]:
    """What ``cam`` sees of the board placed at ``board2cam`` (8-bit mono)."""
    rays = _rays(tuple(cam.K.ravel()), tuple(cam.dist), cam.image_size_px, supersample)
    tex, tx0, ty0 = _texture(board)
    r, t = board2cam[:3, :3], board2cam[:3, 3]
    normal = r[:, 2]
    d = np.concatenate([rays, np.ones((*rays.shape[:-1], 1))], axis=-1)
    lam = float(normal @ t) / (d @ normal)
    pts = lam[..., None] * d - t
    bx = pts @ r[:, 0]
    by = pts @ r[:, 1]
    map_x = ((bx - tx0) * TEXTURE_PX_PER_MM).astype(np.float32)
    map_y = ((by - ty0) * TEXTURE_PX_PER_MM).astype(np.float32)
    behind = lam <= 0
    map_x[behind] = -10.0
    acc = np.zeros(cam.image_size_px[::-1], np.float32)
    for i in range(len(rays)):
        acc += cv2.remap(
            tex, map_x[i], map_y[i], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND
        )
    img = acc / len(rays)
    if rng is not None and noise_grey > 0:
        img = img + rng.normal(0.0, noise_grey, img.shape)
    return np.asarray(np.clip(np.round(img), 0, 255), dtype=np.uint8)


def render_pair(
    board: BoardSpec,
    rig: StereoRig,
    board2cam: FloatArray,
    *,
    rng: np.random.Generator | None = None,
    noise_grey: float = 1.5,
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    left = render_board(board, rig.left, board2cam, rng=rng, noise_grey=noise_grey)
    right = render_board(board, rig.right, rig.cam2cam_r @ board2cam, rng=rng, noise_grey=noise_grey)
    return left, right


def small_rig(baseline_mm: float = 60.0, convergence_deg: float = 8.0) -> StereoRig:
    """A 640 x 480 rig with mild distortion: small enough to render fast in tests."""
    k = np.array([[820.0, 0.0, 322.0], [0.0, 818.0, 236.0], [0.0, 0.0, 1.0]])
    left = PinholeCamera(k, np.array([-0.12, 0.09, 0.0004, -0.0003, 0.0]), (640, 480))
    k_r = np.array([[826.0, 0.0, 316.0], [0.0, 825.0, 243.0], [0.0, 0.0, 1.0]])
    right = PinholeCamera(k_r, np.array([-0.10, 0.07, -0.0002, 0.0005, 0.0]), (640, 480))
    cam_r2cam = make_transform(np.array([0.0, -np.radians(convergence_deg), 0.0]), [baseline_mm, 0.0, 0.0])
    cam2cam_r = invert(cam_r2cam)
    return StereoRig(left, right, cam2cam_r[:3, :3], cam2cam_r[:3, 3])


def look_at_board(
    board: BoardSpec, distance_mm: float, tilt_deg: float, azimuth_deg: float, roll_deg: float
) -> FloatArray:
    """``board2cam`` for a camera at ``distance_mm`` from the board centre, its optical axis through the
    centre and tilted from the board normal."""
    from scipy.spatial.transform import Rotation

    tilt = Rotation.from_rotvec(
        np.radians(tilt_deg) * np.array([np.cos(np.radians(azimuth_deg)), np.sin(np.radians(azimuth_deg)), 0])
    )
    cam2board_r = tilt * Rotation.from_rotvec([0.0, 0.0, np.radians(roll_deg)])
    axis = cam2board_r.apply([0.0, 0.0, 1.0])
    centre = board.centre_mm()
    cam2board = make_transform(cam2board_r.as_matrix(), centre - distance_mm * axis)
    return invert(cam2board)


# ------------------------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("spec", ["chessboard:9x6:12", "charuco:8x6:10:7:DICT_5X5_100"])
def test_rendered_corners_are_detected_where_the_camera_model_puts_them(spec: str) -> None:
    board = parse_board(spec)
    rig = small_rig()
    b2c = look_at_board(board, 260.0, 25.0, 40.0, 15.0)
    img, _ = render_pair(board, rig, b2c, rng=np.random.default_rng(1))
    view = detect_board(img, board, "v")
    assert view is not None
    truth = rig.left.project(transform_points(b2c, view.object_points(board)))
    err = np.linalg.norm(view.corners_px - truth, axis=1)
    assert float(np.sqrt(np.mean(err**2))) < 0.08
    assert float(err.max()) < 0.3
    if board.kind == "chessboard":
        assert view.complete and view.ids.tolist() == list(range(board.corner_count))


def test_detection_order_is_canonical_when_the_board_is_upside_down() -> None:
    board = parse_board("chessboard:9x6:12")
    rig = small_rig()
    for roll in (0.0, 180.0):
        b2c = look_at_board(board, 260.0, 15.0, 0.0, roll)
        img = render_board(board, rig.left, b2c)
        view = detect_board(img, board)
        assert view is not None
        truth = rig.left.project(transform_points(b2c, board.object_points()))
        assert float(np.max(np.linalg.norm(view.corners_px - truth, axis=1))) < 0.3
