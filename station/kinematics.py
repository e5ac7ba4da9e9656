"""UR e-Series kinematics: forward, closed-form inverse (all solutions) and reachability.

The station (recipe validation, hand-eye pose planning) and the UR controller simulator share this one
model so a pose the station plans is a pose the simulated controller can reach. Standard Denavit-Hartenberg
convention, ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, with the parameters Universal Robots publishes for
each arm ("DH parameters for calculations of kinematics and dynamics"). The flange frame is DH frame 6, which
is the controller's tool flange (the TCP with a zero offset). Millimetres and radians throughout.

The inverse is the closed form for arms with three parallel middle axes (shoulder, elbow, wrist 1): up to
8 solutions from the shoulder (2) x wrist (2) x elbow (2) branches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_TWO_PI = 2.0 * math.pi
_SAME_SOLUTION_RAD = 1e-5


@dataclass(frozen=True)
class URModel:
    """DH parameters of one arm (mm, rad) and its joint limits (rad)."""

    name: str
    d_mm: tuple[float, float, float, float, float, float]
    a_mm: tuple[float, float, float, float, float, float]
    alpha_rad: tuple[float, float, float, float, float, float]
    q_min_rad: tuple[float, ...] = (-_TWO_PI,) * 6
    q_max_rad: tuple[float, ...] = (_TWO_PI,) * 6
    max_reach_mm: float = 0.0

    @property
    def d1(self) -> float:
        return self.d_mm[0]

    @property
    def a2(self) -> float:
        return self.a_mm[1]

    @property
    def a3(self) -> float:
        return self.a_mm[2]

    @property
    def d4(self) -> float:
        return self.d_mm[3]

    @property
    def d5(self) -> float:
        return self.d_mm[4]

    @property
    def d6(self) -> float:
        return self.d_mm[5]


_HALF_PI = math.pi / 2.0
_UR_ALPHA = (_HALF_PI, 0.0, 0.0, _HALF_PI, -_HALF_PI, 0.0)

MODELS: dict[str, URModel] = {
    # Universal Robots, "DH parameters for calculations of kinematics and dynamics" (e-Series).
    "ur5e": URModel(
        name="ur5e",
        d_mm=(162.5, 0.0, 0.0, 133.3, 99.7, 99.6),
        a_mm=(0.0, -425.0, -392.2, 0.0, 0.0, 0.0),
        alpha_rad=_UR_ALPHA,
        max_reach_mm=850.0,
    ),
    "ur10e": URModel(
        name="ur10e",
        d_mm=(180.7, 0.0, 0.0, 174.15, 119.85, 116.55),
        a_mm=(0.0, -612.7, -571.55, 0.0, 0.0, 0.0),
        alpha_rad=_UR_ALPHA,
        max_reach_mm=1300.0,
    ),
}


def get_model(name: str) -> URModel:
    """The model called ``name`` (case-insensitive: "ur5e", "ur10e"); ValueError for anything else."""
    key = name.strip().lower()
    if key not in MODELS:
        raise ValueError(f"unknown UR model {name!r}; expected one of {sorted(MODELS)}")
    return MODELS[key]


def _dh(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def joint_transforms(model: URModel, q_rad: ArrayLike) -> list[FloatArray]:
    """The six ``frame_i2frame_(i-1)`` DH transforms for joint angles ``q_rad``."""
    q = np.asarray(q_rad, dtype=np.float64).reshape(6)
    return [_dh(float(q[i]), model.d_mm[i], model.a_mm[i], model.alpha_rad[i]) for i in range(6)]


def _forward_py(model: URModel, q: list[float]) -> list[list[float]]:
    """Pure-float forward kinematics (top 3 rows): the closed form of the six DH products for the UR
    twist angles, about 20 times cheaper than chained 4 x 4 products (the simulator calls it every cycle)."""
    if model.alpha_rad != _UR_ALPHA:
        return _forward_chain(model, q)
    d1, a2, a3, d4, d5, d6 = model.d1, model.a2, model.a3, model.d4, model.d5, model.d6
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    q23 = q[1] + q[2]
    c23, s23 = math.cos(q23), math.sin(q23)
    q234 = q23 + q[3]
    c234, s234 = math.cos(q234), math.sin(q234)
    c5, s5 = math.cos(q[4]), math.sin(q[4])
    c6, s6 = math.cos(q[5]), math.sin(q[5])
    u = c1 * c234 * c5 + s1 * s5
    w = c234 * c5 * s1 - c1 * s5
    return [
        [
            -c1 * s234 * s6 + c6 * u,
            -(c1 * c6 * s234 + s6 * u),
            -c1 * c234 * s5 + c5 * s1,
            a2 * c1 * c2 + a3 * c1 * c23 - c1 * c234 * d6 * s5 + c1 * d5 * s234 + c5 * d6 * s1 + d4 * s1,
        ],
        [
            c6 * w - s1 * s234 * s6,
            -c6 * s1 * s234 - s6 * w,
            -(c1 * c5 + c234 * s1 * s5),
            a2 * c2 * s1 + a3 * c23 * s1 - c1 * c5 * d6 - c1 * d4 - c234 * d6 * s1 * s5 + d5 * s1 * s234,
        ],
        [
            c234 * s6 + c5 * c6 * s234,
            c234 * c6 - c5 * s234 * s6,
            -s234 * s5,
            a2 * s2 + a3 * s23 - c234 * d5 + d1 - d6 * s234 * s5,
        ],
    ]


def _forward_chain(model: URModel, q: list[float]) -> list[list[float]]:
    """Generic DH chain (top 3 rows) for twist angles other than the UR ones."""
    out = np.eye(4)
    for i in range(6):
        out = out @ _dh(q[i], model.d_mm[i], model.a_mm[i], model.alpha_rad[i])
    rows: list[list[float]] = out[:3].tolist()
    return rows


def forward(model: URModel, q_rad: ArrayLike) -> FloatArray:
    """``flange2base`` (4 x 4, mm) for joint angles ``q_rad`` (6, rad)."""
    q = [float(v) for v in np.asarray(q_rad, dtype=np.float64).reshape(6)]
    m = _forward_py(model, q)
    m.append([0.0, 0.0, 0.0, 1.0])
    return np.array(m)


def forward_many(model: URModel, q_rad: ArrayLike) -> FloatArray:
    """``flange2base`` for a batch of joint vectors: ``(N, 6)`` rad -> ``(N, 4, 4)`` mm."""
    q = np.asarray(q_rad, dtype=np.float64).reshape(-1, 6)
    return np.array([forward(model, row) for row in q]).reshape(-1, 4, 4)


def forward_tcp(model: URModel, q_rad: ArrayLike, tcp2flange: ArrayLike | None = None) -> FloatArray:
    """``tcp2base`` for joint angles and a TCP offset (``tcp2flange``, identity when None)."""
    flange2base = forward(model, q_rad)
    if tcp2flange is None:
        return flange2base
    out: FloatArray = flange2base @ np.asarray(tcp2flange, dtype=np.float64).reshape(4, 4)
    return out


def _clip_unit(x: float, tol: float) -> float | None:
    """acos/asin argument clipped to [-1, 1]; None when it lies further outside than ``tol``."""
    if x > 1.0 + tol or x < -1.0 - tol:
        return None
    return min(1.0, max(-1.0, x))


def _wrap(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % _TWO_PI - math.pi


def _solutions_raw(model: URModel, t: FloatArray, q6_free: float, tol: float) -> list[list[float]]:
    """All closed-form solutions for flange2base ``t``, each joint in [-pi, pi)."""
    d1, a2, a3, d4, d5, d6 = model.d1, model.a2, model.a3, model.d4, model.d5, model.d6
    r = t[:3, :3].tolist()
    p = t[:3, 3].tolist()
    # wrist centre (origin of frame 5): back along the flange z axis by d6
    p05 = (p[0] - d6 * r[0][2], p[1] - d6 * r[1][2])
    rxy = math.hypot(p05[0], p05[1])
    if rxy < 1e-9:
        return []  # wrist centre on the base axis: shoulder singularity, infinitely many q1
    c1 = _clip_unit(d4 / rxy, tol)
    if c1 is None:
        return []  # wrist centre inside the cylinder of radius d4 around the base axis
    phi = math.atan2(p05[1], p05[0])
    psi = math.acos(c1)
    out: list[list[float]] = []
    for q1 in (phi + psi + _HALF_PI, phi - psi + _HALF_PI):
        s1, c1_ = math.sin(q1), math.cos(q1)
        c5 = _clip_unit((p[0] * s1 - p[1] * c1_ - d4) / d6, tol)
        if c5 is None:
            continue
        acos5 = math.acos(c5)
        for q5 in (acos5, -acos5):
            s5 = math.sin(q5)
            # q6 from the base x and y axes seen in the flange frame (rows of r)
            if abs(s5) < 1e-6:
                # wrist singularity (wrist 3 axis parallel to the shoulder axes): q6 is free, take q_near's.
                # acos(1 - eps) is already 2e-8, and the atan2 below would only see rounding noise.
                q6 = q6_free
            else:
                q6 = math.atan2((-r[0][1] * s1 + r[1][1] * c1_) / s5, (r[0][0] * s1 - r[1][0] * c1_) / s5)
            # planar 3-link problem for q2, q3, q4 in frame 1 (closed form of T14 = T01^-1 T T56^-1 T45^-1)
            c5_, c6, s6 = math.cos(q5), math.cos(q6), math.sin(q6)
            x04x = -s5 * (r[0][2] * c1_ + r[1][2] * s1) - c5_ * (
                s6 * (r[0][1] * c1_ + r[1][1] * s1) - c6 * (r[0][0] * c1_ + r[1][0] * s1)
            )
            x04y = c5_ * (r[2][0] * c6 - r[2][1] * s6) - r[2][2] * s5
            p13x = (
                d5 * (s6 * (r[0][0] * c1_ + r[1][0] * s1) + c6 * (r[0][1] * c1_ + r[1][1] * s1))
                - d6 * (r[0][2] * c1_ + r[1][2] * s1)
                + p[0] * c1_
                + p[1] * s1
            )
            p13y = p[2] - d1 - d6 * r[2][2] + d5 * (r[2][1] * c6 + r[2][0] * s6)
            c3 = _clip_unit((p13x * p13x + p13y * p13y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3), tol)
            if c3 is None:
                continue
            acos3 = math.acos(c3)
            for q3 in (acos3, -acos3):
                s3 = math.sin(q3)
                ka, kb = a2 + a3 * c3, a3 * s3
                q2 = math.atan2(ka * p13y - kb * p13x, ka * p13x + kb * p13y)
                c23, s23 = math.cos(q2 + q3), math.sin(q2 + q3)
                q4 = math.atan2(c23 * x04y - s23 * x04x, x04x * c23 + x04y * s23)
                out.append([_wrap(q1), _wrap(q2), _wrap(q3), _wrap(q4), _wrap(q5), _wrap(q6)])
    return out


def _wrapped_distance(rows: FloatArray, q: FloatArray) -> FloatArray:
    """Largest per-joint angle difference, modulo whole turns, of each row to ``q``."""
    diff = (rows - q + math.pi) % _TWO_PI - math.pi
    out: FloatArray = np.abs(diff).max(axis=1)
    return out


def _nearest_representation(q: FloatArray, q_near: FloatArray, model: URModel) -> FloatArray:
    """Shift each joint by whole turns towards ``q_near``, staying inside the joint limits (rows of q)."""
    turns = np.round((q_near - q) / _TWO_PI)
    cand = q + turns * _TWO_PI
    inside = (cand >= np.array(model.q_min_rad)) & (cand <= np.array(model.q_max_rad))
    out: FloatArray = np.where(inside, cand, q)
    return out


def inverse(
    model: URModel,
    flange2base: ArrayLike,
    q_near_rad: ArrayLike | None = None,
    *,
    tol_mm: float = 1e-3,
    tol_rad: float = 1e-6,
) -> FloatArray:
    """All analytic solutions ``(N, 6)`` (rad) for a flange pose; N = 0 when out of reach.

    Without ``q_near_rad`` every joint is in [-pi, pi). With it, each joint is moved by whole turns towards
    ``q_near_rad`` (within the joint limits) and the rows are sorted by distance to it, nearest first, so
    ``inverse(...)[0]`` is what a controller's ``get_inverse_kin(x, qnear)`` would choose. Each solution is
    checked against ``forward`` (``tol_mm`` in position, ``tol_rad`` per rotation-matrix element) so that
    branches that drifted are dropped rather than returned wrong. Near a singularity (elbow stretched or
    folded) a closed-form solution is only good to about sqrt(machine epsilon) x reach, ~1e-5 mm.
    """
    t = np.asarray(flange2base, dtype=np.float64).reshape(4, 4)
    q_near = None if q_near_rad is None else np.asarray(q_near_rad, dtype=np.float64).reshape(6)
    q6_free = 0.0 if q_near is None else _wrap(float(q_near[5]))
    rows: list[FloatArray] = []
    raw = _solutions_raw(model, t, q6_free, tol=1e-9)
    if raw:
        cand = np.array(raw)
        check = forward_many(model, cand)
        pos_err = np.abs(check[:, :3, 3] - t[:3, 3]).max(axis=1)
        rot_err = np.abs(check[:, :3, :3] - t[:3, :3]).max(axis=(1, 2))
        cand = cand[(pos_err <= tol_mm) & (rot_err <= tol_rad)]
        if q_near is not None:
            cand = _nearest_representation(cand, q_near, model)
        for q in cand:
            # branches that coincide at a singularity (elbow stretched, wrist centre on the d4 cylinder)
            # come out a few 1e-8 rad apart: they are one configuration
            if not rows or _wrapped_distance(np.array(rows), q).min() > _SAME_SOLUTION_RAD:
                rows.append(q)
    if not rows:
        return np.empty((0, 6))
    sols = np.array(rows)
    if q_near is not None:
        order = np.argsort(np.linalg.norm(sols - q_near, axis=1), kind="stable")
        sols = sols[order]
    return sols


def inverse_nearest(
    model: URModel, flange2base: ArrayLike, q_near_rad: ArrayLike, *, tol_mm: float = 1e-3
) -> FloatArray | None:
    """The one solution nearest ``q_near_rad`` (as ``inverse(...)[0]``), or None; cheap enough per cycle."""
    t = np.asarray(flange2base, dtype=np.float64).reshape(4, 4)
    q_near = [float(v) for v in np.asarray(q_near_rad, dtype=np.float64).reshape(6)]
    raw = _solutions_raw(model, t, _wrap(q_near[5]), tol=1e-9)
    best: list[float] | None = None
    best_d = math.inf
    for sol in raw:
        shifted = []
        for i in range(6):
            cand = sol[i] + round((q_near[i] - sol[i]) / _TWO_PI) * _TWO_PI
            inside = model.q_min_rad[i] <= cand <= model.q_max_rad[i]
            shifted.append(cand if inside else sol[i])
        d = sum((a - b) * (a - b) for a, b in zip(shifted, q_near, strict=True))
        if d < best_d:
            best, best_d = shifted, d
    if best is None:
        return None
    check = _forward_py(model, best)
    tt = t.tolist()
    if max(abs(check[i][3] - tt[i][3]) for i in range(3)) > tol_mm:
        return None
    if max(abs(check[i][j] - tt[i][j]) for i in range(3) for j in range(3)) > 1e-6:
        return None
    return np.array(best)


def inverse_tcp(
    model: URModel,
    tcp2base: ArrayLike,
    tcp2flange: ArrayLike | None = None,
    q_near_rad: ArrayLike | None = None,
) -> FloatArray:
    """``inverse`` for a TCP pose: ``flange2base = tcp2base @ inv(tcp2flange)``."""
    t = np.asarray(tcp2base, dtype=np.float64).reshape(4, 4)
    if tcp2flange is not None:
        t = t @ np.linalg.inv(np.asarray(tcp2flange, dtype=np.float64).reshape(4, 4))
    return inverse(model, t, q_near_rad)


def reachable(model: URModel, tcp2base: ArrayLike, tcp2flange: ArrayLike | None = None) -> bool:
    """True when some joint configuration within the joint limits puts the TCP at ``tcp2base``.

    A kinematic check only: it knows nothing about collisions, safety planes or singular paths.
    """
    return len(inverse_tcp(model, tcp2base, tcp2flange)) > 0
