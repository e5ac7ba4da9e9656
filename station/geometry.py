"""Poses, frames, the pinhole camera with OpenCV distortion, epipolar geometry and triangulation.

One implementation that measurement, calibration and robot mapping all share. Conventions (DESIGN.md 5):
millimetres and radians; a 4 x 4 transform named ``a2b`` maps coordinates in frame a to frame b; a UR pose
``[x, y, z, rx, ry, rz]`` is ``tcp2base`` with a rotation vector; pixels are 0-based with the centre of the
top-left pixel at (0, 0); stereo follows OpenCV, ``X_cam_r = R @ X_cam + T``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------------------------- transforms


def pose_to_matrix(pose_mm_rotvec: ArrayLike) -> FloatArray:
    """UR pose [x, y, z, rx, ry, rz] (mm, rotation vector in rad) -> 4 x 4 ``tcp2base``."""
    p = np.asarray(pose_mm_rotvec, dtype=np.float64).reshape(6)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    out[:3, 3] = p[:3]
    return out


def matrix_to_pose(a2b: ArrayLike) -> FloatArray:
    """4 x 4 transform -> UR pose [x, y, z, rx, ry, rz] (mm, rotation vector with angle in [0, pi])."""
    m = np.asarray(a2b, dtype=np.float64).reshape(4, 4)
    out = np.empty(6)
    out[:3] = m[:3, 3]
    out[3:] = Rotation.from_matrix(m[:3, :3]).as_rotvec()
    return out


def make_transform(rotation: ArrayLike, translation_mm: ArrayLike) -> FloatArray:
    """Build a 4 x 4 transform from a 3 x 3 rotation (or rotation vector) and a translation."""
    r = np.asarray(rotation, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(r).as_matrix() if r.shape == (3,) else r.reshape(3, 3)
    out[:3, 3] = np.asarray(translation_mm, dtype=np.float64).reshape(3)
    return out


def _as_matrix4(a2b: ArrayLike) -> FloatArray:
    """A 4 x 4 float64 array; an array that already is one is used as it is (no conversion overhead: these
    helpers run dozens of times per rendered pair)."""
    if type(a2b) is np.ndarray and a2b.dtype == np.float64 and a2b.shape == (4, 4):
        return a2b
    return np.asarray(a2b, dtype=np.float64).reshape(4, 4)


_EYE4 = np.eye(4)
_EYE4.setflags(write=False)


def invert(a2b: ArrayLike) -> FloatArray:
    """``a2b`` -> ``b2a`` for a rigid transform, without a general matrix inverse."""
    m = _as_matrix4(a2b)
    out = _EYE4.copy()
    rt = m[:3, :3].T
    out[:3, :3] = rt
    out[:3, 3] = -rt @ m[:3, 3]
    return out


def compose(*transforms: ArrayLike) -> FloatArray:
    """Chain transforms left to right as matrix products: ``compose(b2c, a2b) == a2c``."""
    out: FloatArray = _EYE4
    for t in transforms:
        out = out @ _as_matrix4(t)
    return out if transforms else _EYE4.copy()


def transform_points(a2b: ArrayLike, points_a: ArrayLike) -> FloatArray:
    """Map N x 3 points from frame a to frame b."""
    m = _as_matrix4(a2b)
    if type(points_a) is np.ndarray and points_a.dtype == np.float64 and points_a.ndim == 2:
        p = points_a if points_a.shape[1] == 3 else points_a.reshape(-1, 3)
    else:
        p = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    out: FloatArray = p @ m[:3, :3].T + m[:3, 3]
    return out


def is_rotation(r: ArrayLike, tol: float = 1e-6) -> bool:
    """True when r is a proper rotation matrix (orthonormal, determinant +1) within tol."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        return False
    return bool(np.allclose(m.T @ m, np.eye(3), atol=tol) and abs(np.linalg.det(m) - 1.0) < tol)


def rotation_angle_rad(r: ArrayLike) -> float:
    """Angle of a rotation matrix (rad), robust near 0 and pi."""
    m = np.asarray(r, dtype=np.float64).reshape(3, 3)
    return float(np.linalg.norm(Rotation.from_matrix(m).as_rotvec()))


def interpolate_transform(a2b_0: ArrayLike, a2b_1: ArrayLike, fraction: float) -> FloatArray:
    """Rigid interpolation: linear in translation, slerp in rotation (never rotation vectors by component)."""
    m0 = np.asarray(a2b_0, dtype=np.float64).reshape(4, 4)
    m1 = np.asarray(a2b_1, dtype=np.float64).reshape(4, 4)
    rots = Rotation.from_matrix(np.stack([m0[:3, :3], m1[:3, :3]]))
    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], rots)([fraction]).as_matrix()[0]
    out[:3, 3] = (1.0 - fraction) * m0[:3, 3] + fraction * m1[:3, 3]
    return out


def skew(v: ArrayLike) -> FloatArray:
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


# ------------------------------------------------------------------------------------------------ cameras


def _as_points2(pts: ArrayLike) -> FloatArray:
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole camera with OpenCV's 5-coefficient distortion (k1, k2, p1, p2, k3).

    ``K`` maps normalised coordinates to pixels; ``image_size_px`` is (width, height).
    """

    K: FloatArray
    dist: FloatArray = field(default_factory=lambda: np.zeros(5))
    image_size_px: tuple[int, int] = (1280, 1024)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        d = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).ravel()[:5]
        d[: given.size] = given
        object.__setattr__(self, "dist", d)
        w, h = self.image_size_px
        object.__setattr__(self, "image_size_px", (int(w), int(h)))

    # --- normalised <-> pixel
    def distort_normalized(self, xy: ArrayLike) -> FloatArray:
        """Ideal normalised coordinates -> distorted normalised coordinates."""
        p = _as_points2(xy)
        k1, k2, p1, p2, k3 = self.dist
        x, y = p[:, 0], p[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.column_stack([xd, yd])

    def normalized_to_pixels(self, xy: ArrayLike, *, distort: bool = True) -> FloatArray:
        p = self.distort_normalized(xy) if distort else _as_points2(xy)
        k = self.K
        u = k[0, 0] * p[:, 0] + k[0, 1] * p[:, 1] + k[0, 2]
        v = k[1, 1] * p[:, 1] + k[1, 2]
        return np.column_stack([u, v])

    def pixels_to_normalized(self, pts_px: ArrayLike, *, undistort: bool = True) -> FloatArray:
        """Pixel coordinates -> ideal normalised coordinates (Newton iteration on the distortion model)."""
        p = _as_points2(pts_px)
        k = self.K
        yd = (p[:, 1] - k[1, 2]) / k[1, 1]
        xd = (p[:, 0] - k[0, 2] - k[0, 1] * yd) / k[0, 0]
        if not undistort or not np.any(self.dist):
            return np.column_stack([xd, yd])
        return self._undistort_normalized(np.column_stack([xd, yd]))

    def _undistort_normalized(self, target: FloatArray) -> FloatArray:
        k1, k2, p1, p2, k3 = self.dist
        est = target.copy()
        for _ in range(30):
            x, y = est[:, 0], est[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d_radial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target[:, 0]
            fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target[:, 1]
            j11 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j12
            dx = (j22 * fx - j12 * fy) / det
            dy = (j11 * fy - j12 * fx) / det
            est[:, 0] -= dx
            est[:, 1] -= dy
            if float(np.max(np.abs(dx) + np.abs(dy), initial=0.0)) < 1e-15:
                break
        return est

    # --- public operations
    def project(self, points_cam_mm: ArrayLike) -> FloatArray:
        """N x 3 points in this camera's frame (mm) -> N x 2 distorted pixel coordinates."""
        p = np.asarray(points_cam_mm, dtype=np.float64).reshape(-1, 3)
        # distort_normalized and normalized_to_pixels inlined, with the same operations in the same order
        # (so the same bits), without their intermediate N x 2 arrays: the renderer projects small point
        # sets dozens of times per pair, where the overhead is the cost
        z = p[:, 2]
        x = p[:, 0] / z
        y = p[:, 1] / z
        k1, k2, p1, p2, k3 = self.dist.tolist()
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        k = self.K
        out = np.empty((len(p), 2))
        out[:, 0] = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
        out[:, 1] = k[1, 1] * yd + k[1, 2]
        return out

    def undistort_points(self, pts_px: ArrayLike) -> FloatArray:
        """Distorted pixels -> ideal (distortion-free) pixels of the same camera matrix."""
        return self.normalized_to_pixels(self.pixels_to_normalized(pts_px), distort=False)

    def rays(self, pts_px: ArrayLike) -> FloatArray:
        """Unit viewing rays (camera frame) through distorted pixel coordinates."""
        n = self.pixels_to_normalized(pts_px)
        r = np.column_stack([n, np.ones(len(n))])
        out: FloatArray = r / np.linalg.norm(r, axis=1, keepdims=True)
        return out

    def contains(self, pts_px: ArrayLike, margin_px: float = 0.0) -> NDArray[np.bool_]:
        """Which pixel coordinates lie inside the image (pixel centres 0..w-1, 0..h-1)."""
        p = _as_points2(pts_px)
        w, h = self.image_size_px
        return (
            (p[:, 0] >= -0.5 + margin_px)
            & (p[:, 0] <= w - 0.5 - margin_px)
            & (p[:, 1] >= -0.5 + margin_px)
            & (p[:, 1] <= h - 0.5 - margin_px)
        )


# ------------------------------------------------------------------------------------------------- stereo


@dataclass(frozen=True)
class StereoRig:
    """Two calibrated cameras; the left camera frame ``cam`` is the stereo reference.

    ``R``, ``T`` (mm) map left-camera coordinates to the right camera: ``X_cam_r = R @ X_cam + T``.
    """

    left: PinholeCamera
    right: PinholeCamera
    R: FloatArray
    T: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "T", np.asarray(self.T, dtype=np.float64).reshape(3))

    @property
    def cam2cam_r(self) -> FloatArray:
        return make_transform(self.R, self.T)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def essential(self) -> FloatArray:
        return skew(self.T) @ self.R

    @property
    def fundamental(self) -> FloatArray:
        """F with ``x_r^T F x_l = 0`` for homogeneous *undistorted* pixel coordinates."""
        f: FloatArray = np.linalg.inv(self.right.K).T @ self.essential @ np.linalg.inv(self.left.K)
        return f / np.linalg.norm(f)

    def camera(self, side: str) -> PinholeCamera:
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        return self.left if side == "left" else self.right

    def epipolar_lines(self, pts_px: ArrayLike, from_side: str = "left") -> FloatArray:
        """Epipolar lines in the *other* image of distorted pixel points of ``from_side``.

        Lines (a, b, c) with a^2 + b^2 = 1 hold in the other camera's undistorted pixel coordinates, so
        ``a*u + b*v + c`` is a signed distance in pixels there.
        """
        src = self.camera(from_side)
        h = np.column_stack([src.undistort_points(pts_px), np.ones(len(_as_points2(pts_px)))])
        f = self.fundamental if from_side == "left" else self.fundamental.T
        lines = h @ f.T
        out: FloatArray = lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
        return out

    def epipolar_distance(
        self, pts_left_px: ArrayLike, pts_right_px: ArrayLike, in_side: str = "right"
    ) -> FloatArray:
        """Distance (px) of each point in ``in_side`` to the epipolar line of its partner."""
        if in_side == "right":
            lines = self.epipolar_lines(pts_left_px, "left")
            pts = self.right.undistort_points(pts_right_px)
        else:
            lines = self.epipolar_lines(pts_right_px, "right")
            pts = self.left.undistort_points(pts_left_px)
        out: FloatArray = np.abs(np.sum(lines[:, :2] * pts, axis=1) + lines[:, 2])
        return out

    def projection_matrices(self) -> tuple[FloatArray, FloatArray]:
        """M1 = K1 [I | 0], M2 = K2 [R | T] for undistorted pixel coordinates (the paper's eq. 5)."""
        m1 = self.left.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
        m2 = self.right.K @ np.hstack([self.R, self.T.reshape(3, 1)])
        return m1, m2

    def triangulate(self, pts_left_px: ArrayLike, pts_right_px: ArrayLike) -> FloatArray:
        """Triangulate N point pairs (distorted pixels) into the left camera frame (mm).

        The linear least squares of the paper's eq. (5): with M = K [R | T], each view gives the two
        equations (u m3 - m1) . X = m14 - u m34 and (v m3 - m2) . X = m24 - v m34; the four are solved for X
        in the least-squares sense, on undistorted pixel coordinates, all pairs at once.
        """
        ul = self.left.undistort_points(pts_left_px)
        ur = self.right.undistort_points(pts_right_px)
        if len(ul) != len(ur):
            raise ValueError(f"triangulate: {len(ul)} left points but {len(ur)} right points")
        m1, m2 = self.projection_matrices()
        rows = []
        rhs = []
        for m, uv in ((m1, ul), (m2, ur)):
            for axis in (0, 1):
                c = uv[:, axis : axis + 1]
                rows.append(c * m[2, :3] - m[axis, :3])
                rhs.append(m[axis, 3] - c[:, 0] * m[2, 3])
        a = np.stack(rows, axis=1)  # N x 4 x 3
        b = np.stack(rhs, axis=1)  # N x 4
        ata = np.einsum("nij,nik->njk", a, a)
        atb = np.einsum("nij,ni->nj", a, b)
        out: FloatArray = np.linalg.solve(ata, atb[..., None])[..., 0]
        return out

    def project(self, points_cam_mm: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Points in the left camera frame -> distorted pixels in the left and right images."""
        p = np.asarray(points_cam_mm, dtype=np.float64).reshape(-1, 3)
        return self.left.project(p), self.right.project(transform_points(self.cam2cam_r, p))

    def reprojection_error(
        self, points_cam_mm: ArrayLike, pts_left_px: ArrayLike, pts_right_px: ArrayLike
    ) -> FloatArray:
        """Per point, the RMS over both images of the distance between observed and reprojected pixels."""
        pl, pr = self.project(points_cam_mm)
        el = np.linalg.norm(pl - _as_points2(pts_left_px), axis=1)
        er = np.linalg.norm(pr - _as_points2(pts_right_px), axis=1)
        out: FloatArray = np.sqrt(0.5 * (el**2 + er**2))
        return out
