"""Foot lock: a generated root path that follows the planted foot instead of gliding over it.

The FCRBM predicts the root's floor velocity as three of its features, loosely coupled to the
legs' phase: on the shipped model a neutral walk's stance foot slides at a median 0.24 m/s, where
recorded Bandai walks slide at 0.01 m/s (``benchmarks/results/walks.txt``). The legs themselves
step; it is the root that glides.

The lock moves the root, never a joint: each frame, every foot point (ankle and toe joints) gets
a weight for "this point is planted", and the root's floor position is shifted by minus the
weighted mean of the planted points' floor displacement, so a planted point stays where it was.
The heading, the pose and the model's own history window are untouched (the model keeps
conditioning on what it predicted), so the lock cannot feed back into the FCRBM's dynamics.

A point's weight is the product of two ramps:
- height: 1 within ``height_margin`` of its planted height (its lowest height in a recorded
  window of the checkpoint, see :func:`planted_heights`), 0 from ``height_fade`` above that;
- speed: 1 when the model would move it at most ``slow_speed`` m/s over the floor, 0 from
  ``fast_speed`` (a swinging foot skims the floor at 2-4 m/s and must not drag the body back).
The shift is divided by max(1, sum of weights), so two planted points that disagree are averaged
and one half-planted point is half corrected. A point without a previous position (the first
frame, a re-seed) has weight 0.

Cost: forward kinematics of the leg chains only, vectorised over agents (numpy quaternion
products), about 0.1 ms per frame for one agent. ``GeneratorConfig(foot_lock=True)`` turns it on.

The trade-off, measured on the shipped model's neutral walk (20 s; physics in assist mode):

    lock                  kinematic slide  stance foot  root accel RMS  assist   physics slide
    off                   23 cm/s          0.20 m/s     2.7 m/s^2       0.72 mg  8.9 cm/s
    on                     6               0.03         11.4            1.18     8.0
    on, smoothing 0.05 s  15               0.14         4.9             0.79     8.9

(recorded Bandai walks: stance foot 0.013 m/s, root acceleration 3.3 m/s^2.) The generated legs
jitter from frame to frame (the sampled hidden units; foot acceleration relative to the root
30 m/s^2 RMS against 14 recorded on the earlier checkpoint), so a root pinned to the stance foot jerks with them;
``smoothing_s`` passes the correction through a critically damped follower instead, which keeps
the root smooth but lets most of the glide back. Hence off by default: a kinematic export that
must not slide turns it on, a physics tracker is better fed the smooth path.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from walknet.bvh import Skeleton
from walknet.config import check_numbers
from walknet.gait import GaitJoints


@dataclass
class FootLockConfig:
    """Thresholds of the planted-point weights (metres and metres per second), and the time
    constant of the correction's smoothing (0: applied as computed, the foot held exactly)."""

    height_margin: float = 0.02
    height_fade: float = 0.05
    slow_speed: float = 0.5
    fast_speed: float = 1.5
    smoothing_s: float = 0.0

    def __post_init__(self):
        check_numbers(self, "FootLockConfig", lower=0.0)
        if self.height_fade <= self.height_margin:
            raise ValueError(f"FootLockConfig.height_fade ({self.height_fade}) must exceed "
                             f"height_margin ({self.height_margin})")
        if self.smoothing_s and self.smoothing_s < 0.02:
            raise ValueError(f"FootLockConfig.smoothing_s must be 0 (none) or at least 0.02 s "
                             f"(the follower is unstable below half a 30 fps frame), got "
                             f"{self.smoothing_s}")
        if self.fast_speed <= self.slow_speed:
            raise ValueError(f"FootLockConfig.fast_speed ({self.fast_speed}) must exceed "
                             f"slow_speed ({self.slow_speed})")

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# Pure functions


def ramp_down(x: np.ndarray, full: float, none: float) -> np.ndarray:
    """1 at or below ``full``, 0 at or above ``none``, linear between (elementwise)."""
    return np.clip((none - x) / (none - full), 0.0, 1.0)


def lock_weights(heights: np.ndarray, planted: np.ndarray, speeds: np.ndarray,
                 config: FootLockConfig) -> np.ndarray:
    """(A, P) planted weights in [0, 1].

    heights: (A, P) foot point heights above the floor, m; planted: (P,) their planted heights;
    speeds:  (A, P) floor speed each point would have without the lock, m/s.
    """
    above = heights - planted
    return (ramp_down(above, config.height_margin, config.height_fade)
            * ramp_down(speeds, config.slow_speed, config.fast_speed))


def root_shift(displacement: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(A, 2) floor shift of the root that cancels the planted points' displacement.

    displacement: (A, P, 2) each point's floor displacement since the last frame, m;
    weights:      (A, P) planted weights.
    """
    total = weights.sum(axis=1, keepdims=True)
    return -(weights[..., None] * displacement).sum(axis=1) / np.maximum(total, 1.0)


def foot_point_joints(skeleton: Skeleton) -> list[int]:
    """The ankle joints (:class:`walknet.gait.GaitJoints`) and every joint below them (toes)."""
    out = []
    for ankle in GaitJoints.of(skeleton).ankles:
        todo = [ankle]
        while todo:
            j = todo.pop()
            out.append(j)
            todo.extend(skeleton.children(j))
    return sorted(out)


def quat_matrices(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of (..., 4) unit quaternions in scipy's (x, y, z, w) order."""
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


class ChainKinematics:
    """World positions of a few joints, computing only their ancestor chains (vectorised over a
    batch of poses); matches :func:`walknet.bvh.forward_kinematics` on those joints."""

    def __init__(self, skeleton: Skeleton, joints: list[int]):
        chain = set()
        for j in joints:
            while j >= 0:
                chain.add(j)
                j = int(skeleton.parents[j])
        # BVH order lists every parent before its children.
        self.chain = sorted(chain)
        self.parents = [int(skeleton.parents[j]) for j in self.chain]
        self._slot = {j: i for i, j in enumerate(self.chain)}
        self.joints = [self._slot[j] for j in joints]

    def positions(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """(A, len(joints), 3) from local rotations (A, J, 4) and translations (A, J, 3)."""
        R_local = quat_matrices(rotations[:, self.chain])       # (A, C, 3, 3)
        t_local = translations[:, self.chain]                    # (A, C, 3)
        R = [None] * len(self.chain)
        p = [None] * len(self.chain)
        for i, parent in enumerate(self.parents):
            if parent < 0:
                R[i], p[i] = R_local[:, i], t_local[:, i]
            else:
                k = self._slot[parent]
                R[i] = R[k] @ R_local[:, i]
                p[i] = p[k] + (R[k] @ t_local[:, i, :, None])[..., 0]
        return np.stack([p[i] for i in self.joints], axis=1)


def stance_speed(motion) -> float:
    """Median floor speed, m/s, of the lower foot point of each frame (a :class:`Motion` on a
    Y-up skeleton): about 0.01 for recorded walks, whose stance foot stays put."""
    p = motion.world_positions()[:, foot_point_joints(motion.skeleton)]
    lower = p[1:, :, 1].argmin(axis=1)
    v = np.linalg.norm(np.diff(p[..., [0, 2]], axis=0), axis=-1) * motion.fps
    return float(np.median(v[np.arange(len(v)), lower]))


def planted_heights(heights: np.ndarray) -> np.ndarray:
    """(P,) each foot point's planted height: its lowest over a recorded window (T, P) of
    walking, where every point of a walk touches down at least once in 0.4 s."""
    heights = np.asarray(heights, dtype=float)
    if heights.ndim != 2 or heights.shape[0] < 1:
        raise ValueError(f"heights must be (T, P) with T >= 1, got shape {heights.shape}")
    return heights.min(axis=0)


# --------------------------------------------------------------------------------------------
# State: previous foot positions per agent


class FootLock:
    """The lock for ``n_agents`` agents: :meth:`shift` per frame, :meth:`forget` on a jump.

    skeleton: the agents' skeleton (Y up); planted: (P,) planted heights of
    :func:`foot_point_joints`; fps: frame rate of the stream.
    """

    def __init__(self, skeleton: Skeleton, planted: np.ndarray, fps: float, n_agents: int,
                 config: FootLockConfig | None = None):
        self.config = config or FootLockConfig()
        self.points = foot_point_joints(skeleton)
        self.planted = np.asarray(planted, dtype=float)
        if self.planted.shape != (len(self.points),) or not np.all(np.isfinite(self.planted)):
            raise ValueError(f"planted heights must be {len(self.points)} finite numbers (one per "
                             f"foot point {[skeleton.names[j] for j in self.points]}), got "
                             f"{planted!r}")
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps!r}")
        self.fps = float(fps)
        self._fk = ChainKinematics(skeleton, self.points)
        # Foot points on the model's own path (without the lock's offset), last frame.
        self._prev = np.zeros((n_agents, len(self.points), 2))
        self._known = np.zeros(n_agents, dtype=bool)
        self._target = np.zeros((n_agents, 2))     # summed corrections: the offset to reach
        self._applied = np.zeros((n_agents, 2))    # the offset applied so far
        self._rate = np.zeros((n_agents, 2))       # its rate of change, m/s (the smoothing)
        self.last_weights = np.zeros((n_agents, len(self.points)))

    def forget(self, i: int | np.ndarray) -> None:
        """Agent(s) ``i`` jumped (a re-seed, a new start): no lock on their next frame, and
        no correction still pending from before the jump."""
        self._known[i] = False
        self._target[i] = self._applied[i]
        self._rate[i] = 0.0

    def shift(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """(A, 2) floor shift (file X, Z) to add to each agent's root for this frame's pose
        (rotations (A, J, 4), translations (A, J, 3), root where the last shift left it)."""
        pts = self._fk.positions(rotations, translations)       # (A, P, 3)
        model = pts[..., [0, 2]] - self._applied[:, None]
        disp = model - self._prev
        speeds = np.linalg.norm(disp, axis=-1) * self.fps
        w = lock_weights(pts[..., 1], self.planted, speeds, self.config)
        w[~self._known] = 0.0
        self._target += root_shift(disp, w)
        self._prev = model
        self._known[:] = True
        self.last_weights = w
        before = self._applied.copy()
        tau = self.config.smoothing_s
        if tau > 0:
            # A critically damped follower of the target (semi-implicit Euler, stable for
            # dt < 2 tau): the slow glide of a stance is taken out, the frame-to-frame jitter of
            # the legs is not handed on to the whole body.
            dt, k = 1.0 / self.fps, 1.0 / tau
            self._rate += dt * (k * k * (self._target - self._applied) - 2.0 * k * self._rate)
            self._applied += dt * self._rate
        else:
            self._applied = self._target.copy()
        return self._applied - before
