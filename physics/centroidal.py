"""Centre-of-mass re-planning: a reference whose centre of pressure its feet can give.

A recorded walk posed on this body asks, at some instants, for a centre-of-mass acceleration
that only a centre of pressure outside the planted feet could produce (the model's masses are
de Leva's, not the actor's; finite differences of 30 fps capture are rough). In the linear
inverted pendulum (Kajita et al. 2003) the centre of pressure the reference's centre of mass c
needs is

    p = c_xy - (c_z / g) c''_xy

so a small horizontal shift d(t) of the centre of mass moves it by d - (c_z / g) d''. This module
finds the least shift (smooth, and small in position) that brings p inside the support polygon
of the feet that touch the floor in each frame (a dynamics filter in the sense of Yamane &
Nakamura 2003, on the centroidal model only): one sparse quadratic program over the whole
reference, soft constraints so it is always feasible. :class:`physics.reference.MotionReference`
applies the shift to the pelvis and keeps the feet where they were by leg inverse kinematics.

Angular momentum is left out: the balance QP damps it rather than tracking it, and the
reference's own rate of angular momentum, differentiated twice from capture, is the roughest
signal it has. It is where the generated walks that fall differ most, though (December 22,
measured on the repaired references): the centre of pressure that also supplies the rate of
angular momentum about the centre of mass, p + (-L'_y, L'_x) / (m (g + c''_z)), lies outside the
touching soles by a mean 6.1 cm (95th percentile 12) at valence 4, arousal 0, 14.8 (40) at
valence 4, arousal 4 turning right and 9-14 cm in the generated runs, against 0.4-2.2 cm in
recorded walks and 0.4 in the default generated walk, where this module's pendulum centre of
pressure lies within 0.0-2.5 cm of the soles in all of them. Re-planning on that centre of
pressure instead (the rate smoothed by a Gaussian of one frame) made the 26 generated walks of
bench_balance.py --generated fall more, 151 times in 20 s against 123, and OSQP stopped at its
iteration limit on 2 of 7 walks checked, leaving them unshifted; not kept.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp
from scipy.spatial import ConvexHull, QhullError

GRAVITY = 9.81
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CopShiftConfig:
    """Weights of the re-planning QP (squared terms) and the support's margin.

    w_shift: per m^2 of shift per frame; w_acc: per (m/s^2)^2 of the shift's acceleration;
    w_slack: per m^2 that the centre of pressure stays outside the support (soft constraint);
    margin: the centre of pressure is kept this far (m) inside the support polygon's edges, where
    the polygon is wide enough; touch_height: a sole corner this close to the floor (m) supports.
    """

    w_shift: float = 1.0
    w_acc: float = 1e-4
    w_slack: float = 100.0
    margin: float = 0.01
    touch_height: float = 0.015
    max_shift: float = 0.1

    def __post_init__(self):
        for name in ("w_shift", "w_acc", "w_slack", "margin", "touch_height", "max_shift"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"CopShiftConfig.{name} must be a non-negative number, got {v}")


def lipm_cop(com: np.ndarray, com_acc: np.ndarray, g: float = GRAVITY) -> np.ndarray:
    """(T, 2) centre of pressure a linear inverted pendulum needs: com, com_acc (T, 3), z up."""
    return com[:, :2] - (com[:, 2:3] / g) * com_acc[:, :2]


def support_halfspaces(points: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The convex hull of (n, 2) floor points as half-planes A p <= b ((k, 2), (k,)), shrunk by
    ``margin`` but never below half its own width; None for fewer than three points or a
    degenerate hull (a single edge of a box on the floor)."""
    if len(points) < 3:
        return None
    try:
        hull = ConvexHull(points)
    except QhullError:
        return None
    A, b = hull.equations[:, :2], -hull.equations[:, 2]
    # Half the hull's smallest width (over its edge normals) bounds the shrink.
    width = min(np.max(points @ a) - np.min(points @ a) for a in A)
    return A, b - min(margin, 0.5 * width)


def outside(cop: np.ndarray, support) -> float:
    """How far (m) a (2,) point lies outside half-planes (A, b); 0 inside, nan without support."""
    if support is None:
        return float("nan")
    A, b = support
    return max(0.0, float(np.max(A @ cop - b)))


@dataclass(frozen=True)
class SupportCheck:
    """What a reference's feet can carry, over its frames that plant a foot.

    frames: how many frames plant a foot; unsupported: the fraction of them whose touching sole
    corners span no polygon (a sole standing on an edge or a corner: no centre of pressure a
    loaded foot could hold); cop_out_cm, cop_out_p95_cm: the mean and 95th percentile, over the
    others, of how far (cm) the centre of pressure the centre of mass needs lies outside that
    polygon (0 inside). NaN where no frame qualifies.
    """

    frames: int
    unsupported: float
    cop_out_cm: float
    cop_out_p95_cm: float

    def to_dict(self) -> dict:
        """JSON-able, under the names ``walknet track --json`` gives them; NaN becomes None."""
        def finite(v: float):
            return None if math.isnan(v) else float(v)
        return {"planted_frames": self.frames, "on_sole_edge_fraction": finite(self.unsupported),
                "cop_outside_cm": finite(self.cop_out_cm),
                "cop_outside_p95_cm": finite(self.cop_out_p95_cm)}


def sole_support(corners: np.ndarray, touch_height: float, margin: float):
    """:func:`support_halfspaces` of the sole corners (C, 3) of one frame (z up, the floor at 0)
    that lie below ``touch_height``: the support polygon of the feet that touch, or None."""
    return support_halfspaces(corners[corners[:, 2] < touch_height, :2], margin)


def support_check(cop: np.ndarray, corners: np.ndarray, planted: np.ndarray,
                  touch_height: float) -> SupportCheck:
    """:class:`SupportCheck` of centres of pressure ``cop`` (T, 2), sole corners ``corners``
    (T, C, 3) (z up, the floor at 0; a corner below ``touch_height`` touches) and ``planted``
    (T,) bool, the frames where the reference stands on a foot."""
    cop = np.asarray(cop, dtype=float)
    corners = np.asarray(corners, dtype=float)
    planted = np.asarray(planted, dtype=bool)
    if cop.ndim != 2 or cop.shape[1] != 2 or corners.ndim != 3 or corners.shape[2] != 3 \
            or not (len(cop) == len(corners) == len(planted)) or planted.ndim != 1:
        raise ValueError(f"support_check needs cop (T, 2), corners (T, C, 3) and planted (T,), "
                         f"got {cop.shape}, {corners.shape} and {planted.shape}")
    if not (math.isfinite(touch_height) and touch_height >= 0):
        raise ValueError(f"support_check: touch_height must be a non-negative number, got "
                         f"{touch_height!r}")
    out, none = [], 0
    for t in np.flatnonzero(planted):
        support = sole_support(corners[t], touch_height, margin=0.0)
        if support is None:
            none += 1
        else:
            out.append(outside(cop[t], support))
    n = int(planted.sum())
    d = 100.0 * np.array(out)
    return SupportCheck(n, none / n if n else float("nan"),
                        float(d.mean()) if len(d) else float("nan"),
                        float(np.percentile(d, 95)) if len(d) else float("nan"))


def gradient_matrix(T: int, fps: float) -> sp.csr_matrix:
    """(T, T) matrix of ``np.gradient`` at rate ``fps``: central differences inside, one-sided
    at the ends (the reference's velocities and accelerations are taken this way)."""
    G = sp.lil_matrix((T, T))
    for t in range(1, T - 1):
        G[t, t - 1], G[t, t + 1] = -0.5, 0.5
    G[0, 0], G[0, 1] = -1.0, 1.0
    G[T - 1, T - 2], G[T - 1, T - 1] = -1.0, 1.0
    return (G * fps).tocsr()


def cop_shift(cop: np.ndarray, height: np.ndarray, supports: list, fps: float,
              config: CopShiftConfig = CopShiftConfig()) -> np.ndarray:
    """(T, 2) horizontal centre-of-mass shift d that moves each frame's centre of pressure
    ``cop`` (T, 2) by d - (height / g) d'' into its ``supports`` (T entries of half-planes or
    None: no constraint that frame); ``height`` (T,) the centre of mass's height (m).

    Minimises w_shift |d|^2 + w_acc |d''|^2 + w_slack |s|^2 subject to
    A_t (cop_t + d_t - k_t d''_t) <= b_t + s_t, |d| <= max_shift, with casadi's OSQP; should
    the solver fail, the shift is zero and a warning is logged."""
    T = len(cop)
    if not (np.all(np.isfinite(cop)) and np.all(np.isfinite(height))):
        raise ValueError("cop_shift needs finite centres of pressure and heights")
    if T < 3 or not any(s is not None for s in supports):
        return np.zeros((T, 2))
    G = gradient_matrix(T, fps)
    D = (G @ G).tocsr()      # exactly how the reference's com_acc is taken
    I = sp.identity(T, format="csr")
    k = np.asarray(height, float) / GRAVITY
    # Centre of pressure's change per axis: (I - diag(k) D) d.
    P = (I - sp.diags(k) @ D).tocsr()
    frames, normals, rhs = [], [], []
    for t, s in enumerate(supports):
        if s is not None:
            A, b = s
            frames += [t] * len(b)
            normals.append(A)
            rhs.append(b - A @ cop[t])
    normals, rhs = np.concatenate(normals), np.concatenate(rhs)
    if np.all(rhs >= 0):
        # Already inside everywhere: no shift is the optimum (and OSQP's polish would print that
        # it found no active constraint).
        return np.zeros((T, 2))
    m = len(frames)
    # Variables: d_x (T), d_y (T), one slack per frame (T).
    n = 3 * T
    Pr = P[frames]
    S = sp.csr_matrix((-np.ones(m), (np.arange(m), frames)), shape=(m, T))
    A_ineq = sp.hstack([sp.diags(normals[:, 0]) @ Pr, sp.diags(normals[:, 1]) @ Pr, S])
    A_all = sp.vstack([A_ineq, sp.identity(n)], format="csc")
    lb = np.concatenate([np.full(m, -np.inf), np.full(2 * T, -config.max_shift), np.zeros(T)])
    ub = np.concatenate([rhs, np.full(2 * T, config.max_shift), np.full(T, np.inf)])
    H_d = 2 * (config.w_shift * sp.identity(T) + config.w_acc * (D.T @ D))
    H = sp.block_diag([H_d, H_d, 2 * config.w_slack * sp.identity(T)], format="csc")
    solver = ca.conic("cop_shift", "osqp", {"h": _sparsity(H), "a": _sparsity(A_all)},
                      {"osqp": {"eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 20000,
                                "verbose": False, "polish": True}, "error_on_fail": False})
    sol = solver(h=_dm(H), g=np.zeros(n), a=_dm(A_all), lba=lb, uba=ub)
    x = np.asarray(sol["x"]).ravel()
    status = solver.stats().get("return_status", "?")
    if status not in ("solved", "solved inaccurate") or not np.all(np.isfinite(x)):
        log.warning("centre-of-mass re-planning failed (OSQP: %s); the reference keeps its "
                    "centre of mass", status)
        return np.zeros((T, 2))
    # OSQP meets the bounds to its tolerance only.
    return np.clip(np.stack([x[:T], x[T:2 * T]], axis=1), -config.max_shift, config.max_shift)


def _sparsity(M: sp.csc_matrix) -> ca.Sparsity:
    """The casadi pattern of a scipy CSC matrix with sorted indices."""
    return ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist())


def _dm(M: sp.csc_matrix) -> ca.DM:
    """A casadi DM of a scipy CSC matrix, built from its pattern and values (casadi's own
    conversion of a scipy matrix is ten times slower)."""
    M.sort_indices()
    return ca.DM(_sparsity(M), M.data)
