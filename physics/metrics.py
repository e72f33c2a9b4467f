"""Motion quality and tracking metrics: one definition for kinematic and physics output alike.

Every function is pure numpy over world point positions ``(T, P, 3)`` in metres, in the library's
convention (the file's up axis, ``"y"`` for both corpora; ``up_axis`` selects another), so a take
read from BVH, a generator's output and a simulated humanoid's poses are all measured the same
way. A skeleton is needed only to know which points are the feet.

Points. ``positions`` is either the skeleton's J joints (``Motion.world_positions()``, the
recommended input) or those J joints followed by the End Sites that stick out of their joint
(``world_points(motion)``, in the order of :func:`end_site_joints`), which adds a foot's toe tip
to its points. Zero-length End Sites (Bandai puts one on every leaf) coincide with their joint and
are left out. Joint centres are recommended because a toe tip passes its minimum clearance, a
few cm, in mid-swing at full speed: on the MoDa take the tip dips to 4-5 cm at 3-5 m/s, so with
tips a 5 cm threshold reads swing as contact (80 cm/s of "sliding" at 120 fps, against 11
with joints only).

Floor. Heights are measured from ``floor`` (metres along the up axis, 0 by default, where both
the Bandai floor and the simulated one are). Joint centres sit above the sole: in every Bandai
walk measured the planted toe joint is 3.9-4.3 cm and the ankle 11.7 cm above y = 0, so the floor
is level at 0 and ``floating_cm`` of a recorded Bandai walk is about 4.6 cm, the toe joint's own
height (compare floating with the reference's, not with 0). The MoDa take's floor is tilted: its
planted toe heights follow a plane sloping about 4 cm across the figure-8, which no single floor
height fixes. :func:`estimate_floor` (a low percentile of the lowest foot point's height) is the
height the feet rest at; it is the right ``floor`` only for data whose floor is defined at the
lowest joint (HumanML3D, where GMD's thresholds come from). Used on joint centres standing on a
real floor, it lifts the 5 cm band to the toe joint's swing heights and reports recorded Bandai
walks as sliding at 56 cm/s instead of 4. Pass the same floor for a reference and for
everything compared with it.

What is computed, for a foot point p and the frame pair (t, t+1):

* contact: p's height is below ``contact_height`` (5 cm) at both t and t+1 (as GMD);
* planar speed: the distance p moves in the floor plane from t to t+1, times fps;
* ``foot_slide_cm_s``: the mean planar speed over all (point, frame pair) in contact, cm/s
  (NaN, logged, when nothing is ever in contact);
* ``skate_ratio``: the fraction of frame pairs in which some foot skates; a foot skates when one
  of its points is in contact, moves faster than ``skate_speed`` (0.5 m/s) and its planar speed
  averaged over a centred window of ``skate_window_s`` (0.25 s) is also above ``skate_speed``.
  This is GMD's foot skate ratio (its 5-frame window at 20 fps) with two documented differences:
  the window is in seconds so 30 and 120 fps takes compare, and the window's ends repeat the
  edge value instead of padding with zero speed, which in GMD makes a clip's first and last
  frames less likely to count as skating;
* ``contact_fraction``: the fraction of (foot, frame pair) in which the foot has a point in
  contact;
* ``penetration_cm``: the mean depth below the floor over the (point, frame) pairs that are
  below it (0 when none is), ``penetration_max_cm`` the deepest;
* ``floating_cm``: the lowest foot point's height above the floor, counted as 0 in frames where it
  is below (that is penetration), averaged over frames.

Tracking: :func:`mpjpe_cm` (global, no alignment), :func:`falls_per_minute`,
:func:`survival_time`, :func:`assist_share`.
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d

from walknet.bvh import Motion, Skeleton

log = logging.getLogger(__name__)

UP_AXES = {"x": 0, "y": 1, "z": 2}
STANDARD_GRAVITY = 9.81
# End Sites shorter than this coincide with their joint (Bandai's are all exactly zero).
MIN_END_SITE_M = 1e-3


# --------------------------------------------------------------------------------------------
# Points and feet


def end_site_joints(skeleton: Skeleton) -> list[int]:
    """Joints whose End Site sticks out of them (offset >= 1 mm), in index order: the layout of the
    End Site points that :func:`world_points` appends after the J joints."""
    return sorted(j for j, off in skeleton.end_sites.items()
                  if np.linalg.norm(off) >= MIN_END_SITE_M)


def world_points(motion: Motion) -> np.ndarray:
    """(T, J + E, 3) world positions in metres: the J joints, then the E End Sites of
    :func:`end_site_joints`."""
    pos = motion.world_positions()
    ends = motion.world_end_sites()
    extra = [ends[j][:, None] for j in end_site_joints(motion.skeleton)]
    return np.concatenate([pos, *extra], axis=1) if extra else pos


_TOKENS = re.compile(r"[A-Z]?[a-z]+|[A-Z]+(?![a-z])|\d+")


def _side(name: str) -> str | None:
    """'left', 'right' or None from a joint name such as Foot_L, LeftFoot, L_Ankle, lFoot."""
    # Split on separators and camel case: "Foot_L" -> foot, l; "lFoot" -> l, foot.
    words = {w.lower() for w in _TOKENS.findall(name.split(":")[-1])}
    left, right = bool(words & {"left", "l"}), bool(words & {"right", "r"})
    if left == right:
        return None
    return "left" if left else "right"


def _ankle_rank(name: str) -> int | None:
    """0 for an ankle, 1 for a foot that is not a toe, None otherwise. "Ankle" wins over "foot"
    because SMPL-style skeletons name the ankle L_Ankle and its toe child L_Foot."""
    low = name.lower()
    if "ankle" in low:
        return 0
    if "foot" in low and "toe" not in low:
        return 1
    return None


def _descendants(skeleton: Skeleton, j: int) -> list[int]:
    out, stack = [], skeleton.children(j)
    while stack:
        c = stack.pop()
        out.append(c)
        stack.extend(skeleton.children(c))
    return sorted(out)


def foot_points(skeleton: Skeleton, end_sites: bool = False) -> dict[str, list[int]]:
    """For "left" and "right": the point indices of that foot, ankle first.

    The ankle is the joint named like an ankle (else a foot, not a toe) with a side marker
    (Foot_L, LeftFoot, L_Ankle, lFoot...), the one nearest the root when several match; the foot's
    other points are every joint below it (toes, heels) and, with ``end_sites``, their End Sites
    as laid out by :func:`world_points` (index J + k). Raises ValueError naming the joints when a
    foot cannot be found.
    """
    J = skeleton.num_joints
    ends = end_site_joints(skeleton) if end_sites else []
    feet = {}
    for side in ("left", "right"):
        cands = [(rank, skeleton.depth(j), j) for j, n in enumerate(skeleton.names)
                 if _side(n) == side and (rank := _ankle_rank(n)) is not None]
        if not cands:
            raise ValueError(f"cannot find the {side} foot: no joint is named like an ankle or a "
                             f"foot with a {side} marker (e.g. Foot_{side[0].upper()}, "
                             f"{side.capitalize()}Foot); joints are {skeleton.names}")
        ankle = min(cands)[2]
        joints = [ankle] + _descendants(skeleton, ankle)
        feet[side] = joints + [J + k for k, j in enumerate(ends) if j in joints]
    return feet


def _feet_for(positions: np.ndarray, skeleton: Skeleton) -> dict[str, list[int]]:
    J = skeleton.num_joints
    E = len(end_site_joints(skeleton))
    P = positions.shape[1]
    if P == J + E:
        return foot_points(skeleton, end_sites=True)
    if P == J:
        return foot_points(skeleton, end_sites=False)
    raise ValueError(f"positions have {P} points but the skeleton has {J} joints"
                     + (f" ({J + E} with its End Sites)" if E else ""))


# --------------------------------------------------------------------------------------------
# Input checks


def _check_positions(positions, what: str = "positions", min_frames: int = 1) -> np.ndarray:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"{what} must have shape (T, P, 3), got {p.shape}")
    if p.shape[0] < min_frames:
        raise ValueError(f"{what} need at least {min_frames} frames, got {p.shape[0]}")
    bad = ~np.isfinite(p).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"{what} contain NaN or infinite values (first at frame "
                         f"{int(np.flatnonzero(bad)[0])})")
    return p


def _positive(value, name: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return v


def _axes(up_axis: str) -> tuple[int, list[int]]:
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis must be one of {sorted(UP_AXES)}, got {up_axis!r}")
    up = UP_AXES[up_axis]
    return up, [a for a in range(3) if a != up]


# --------------------------------------------------------------------------------------------
# Foot contact metrics


def estimate_floor(positions, skeleton: Skeleton, up_axis: str = "y",
                   percentile: float = 5.0) -> float:
    """The floor height in metres a take's feet stand on: the ``percentile`` (5) of the lowest
    foot point's height over frames.

    A low percentile rather than the minimum so a few glitched frames do not set it; any
    percentile below the share of frames with a foot planted gives the planted height (every
    frame of a walk, over half of a run's).
    """
    p = _check_positions(positions)
    up, _ = _axes(up_axis)
    if not 0.0 <= percentile <= 100.0:
        raise ValueError(f"percentile must be in [0, 100], got {percentile}")
    idx = sorted(i for pts in _feet_for(p, skeleton).values() for i in pts)
    return float(np.percentile(p[:, idx, up].min(axis=1), percentile))


def planar_speeds(points, fps: float, up_axis: str = "y") -> np.ndarray:
    """(T-1, P) speed in m/s of each point in the floor plane from frame t to t+1.

    points: (T, P, 3) metres.
    """
    p = _check_positions(points, "points", min_frames=2)
    fps = _positive(fps, "fps")
    _, plane = _axes(up_axis)
    return np.linalg.norm(np.diff(p[:, :, plane], axis=0), axis=-1) * fps


def contacts(heights, contact_height: float = 0.05) -> np.ndarray:
    """(T-1, P) bool: the point is below ``contact_height`` metres in frames t and t+1.

    heights: (T, P) metres above the floor.
    """
    low = np.asarray(heights) < contact_height
    return low[:-1] & low[1:]


def window_frames(fps: float, seconds: float) -> int:
    """An odd number of frames nearest to ``seconds`` at ``fps`` (at least 1), so the window is
    centred: 5 at 20 fps for 0.25 s (GMD's), 9 at 30 fps, 31 at 120 fps."""
    return 2 * int(round(seconds * fps / 2.0)) + 1


@dataclass
class MotionMetrics:
    """Foot contact quality of one motion (see the module docstring for the exact definitions)."""

    foot_slide_cm_s: float
    skate_ratio: float
    penetration_cm: float
    penetration_max_cm: float
    floating_cm: float
    contact_fraction: float
    floor_m: float = 0.0

    def to_dict(self) -> dict:
        """JSON-able: NaN (no contact, so no sliding speed) becomes None."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in asdict(self).items()}


def motion_metrics(positions, skeleton: Skeleton, fps: float, floor: float = 0.0,
                   up_axis: str = "y", contact_height: float = 0.05, skate_speed: float = 0.5,
                   skate_window_s: float = 0.25) -> MotionMetrics:
    """Foot sliding, skating, penetration and floating of a motion.

    positions:      (T, J, 3) or (T, J + E, 3) world positions in metres (see
                    :func:`world_points`), T >= 2.
    skeleton:       names the feet (:func:`foot_points`).
    fps:            frames per second of ``positions``.
    floor:          floor height in metres along the up axis (0; :func:`estimate_floor`).
    contact_height: a point closer than this to the floor, in metres, may be in contact (0.05).
    skate_speed:    contact faster than this, in m/s, is skating (0.5).
    skate_window_s: the smoothing window of the skating test, in seconds (0.25).
    """
    p = _check_positions(positions, min_frames=2)
    fps = _positive(fps, "fps")
    contact_height = _positive(contact_height, "contact_height")
    skate_speed = _positive(skate_speed, "skate_speed")
    skate_window_s = _positive(skate_window_s, "skate_window_s")
    floor = float(floor)
    if not math.isfinite(floor):
        raise ValueError(f"floor must be a finite height in metres, got {floor!r}")
    up, _ = _axes(up_axis)
    feet = _feet_for(p, skeleton)

    idx = [i for pts in feet.values() for i in pts]
    pts = p[:, idx]                                      # (T, P, 3)
    h = pts[:, :, up] - floor                            # (T, P)
    speed = planar_speeds(pts, fps, up_axis)             # (T-1, P)
    touch = contacts(h, contact_height)                  # (T-1, P)
    smooth = uniform_filter1d(speed, size=window_frames(fps, skate_window_s), axis=0,
                              mode="nearest")
    skating = touch & (speed > skate_speed) & (smooth > skate_speed)

    # Columns of each foot inside ``pts``.
    cols, start = [], 0
    for foot in feet.values():
        cols.append(slice(start, start + len(foot)))
        start += len(foot)
    foot_touch = np.stack([touch[:, c].any(axis=1) for c in cols], axis=1)     # (T-1, F)
    foot_skate = np.stack([skating[:, c].any(axis=1) for c in cols], axis=1)   # (T-1, F)

    if touch.any():
        slide = float(speed[touch].mean() * 100.0)
    else:
        slide = math.nan
        log.warning("no foot point is within %.1f cm of the floor (%.3f m) in two consecutive "
                    "frames of %d; foot_slide_cm_s is NaN", contact_height * 100, floor,
                    p.shape[0])
    depth = -h[h < 0]
    return MotionMetrics(
        foot_slide_cm_s=slide,
        skate_ratio=float(foot_skate.any(axis=1).mean()),
        penetration_cm=float(depth.mean() * 100.0) if depth.size else 0.0,
        penetration_max_cm=float(depth.max() * 100.0) if depth.size else 0.0,
        floating_cm=float(np.clip(h.min(axis=1), 0.0, None).mean() * 100.0),
        contact_fraction=float(foot_touch.mean()),
        floor_m=floor,
    )


# --------------------------------------------------------------------------------------------
# Tracking metrics


def path_repair(anchor, fps: float) -> dict:
    """How far a tracker's stance anchoring moved the reference (physics.anchor).

    anchor: (T, 3) offsets of the root, metres, Y up (``TrackResult.anchor``). Returns
    ``speed_cm_s``, the mean floor-plane speed of the offset (how much faster than its steps
    the reference travelled, or slid), ``max_cm``, the largest floor-plane offset, and
    ``vertical_mean_cm``, the mean vertical one (negative: the reference hovered).
    """
    a = np.asarray(anchor, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 1:
        raise ValueError(f"anchor must be (T >= 1, 3) offsets, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("anchor offsets contain NaN or infinite values")
    plane = a[:, [0, 2]]
    step = np.linalg.norm(np.diff(plane, axis=0), axis=1)
    return {"speed_cm_s": float(100.0 * step.mean() * _positive(fps, "fps")) if len(step) else 0.0,
            "max_cm": float(100.0 * np.linalg.norm(plane, axis=1).max(initial=0.0)),
            "vertical_mean_cm": float(100.0 * a[:, 1].mean())}


def mpjpe_cm(positions, reference) -> float:
    """Global mean per-joint position error in cm: the mean Euclidean distance between matching
    points, over frames and points, with no alignment (a tracker that drifts is penalised).

    positions, reference: (T, P, 3) metres, the same points in the same order.
    """
    a = _check_positions(positions)
    b = _check_positions(reference, "reference")
    if a.shape != b.shape:
        raise ValueError(f"positions {a.shape} and reference {b.shape} must have the same shape")
    return float(np.linalg.norm(a - b, axis=-1).mean() * 100.0)


def root_relative_mpjpe_cm(positions, reference, root: int) -> float:
    """:func:`mpjpe_cm` of the poses alone: every frame's points taken relative to its own
    ``root`` point (an index into P) in both, so the path's error (a walker behind or beside
    its reference) drops out and only the body's shape about its root counts (the root-relative
    MPJPE of the physics-based tracking literature, against the global one above).

    positions, reference: (T, P, 3) metres, the same points in the same order.
    """
    a = _check_positions(positions)
    b = _check_positions(reference, "reference")
    if a.shape != b.shape:
        raise ValueError(f"positions {a.shape} and reference {b.shape} must have the same shape")
    if not (isinstance(root, (int, np.integer)) and 0 <= root < a.shape[1]):
        raise ValueError(f"root must index one of the {a.shape[1]} points, got {root!r}")
    return mpjpe_cm(a - a[:, root:root + 1], b - b[:, root:root + 1])


def _durations(fall_times, duration_s) -> tuple[np.ndarray, float]:
    duration_s = _positive(duration_s, "duration_s")
    t = np.asarray(list(fall_times), dtype=float).reshape(-1)
    if not np.isfinite(t).all() or (t < 0).any() or (t > duration_s + 1e-9).any():
        raise ValueError(f"fall times must lie in [0, {duration_s}] s, got {t.tolist()}")
    return np.sort(t), duration_s


def falls_per_minute(fall_times, duration_s: float) -> float:
    """Falls per minute of simulated time.

    fall_times: times in seconds of each fall (Tracker.fall_times); duration_s: the run's length.
    """
    t, d = _durations(fall_times, duration_s)
    return float(len(t) / (d / 60.0))


def survival_time(fall_times, duration_s: float) -> float:
    """Seconds until the first fall, ``duration_s`` when the run never falls."""
    t, d = _durations(fall_times, duration_s)
    return float(t[0]) if len(t) else d


def assist_share(assist_forces, mass: float, g: float = STANDARD_GRAVITY) -> float:
    """Mean |assist force| / (m g): how much of the body's weight the assist holds up on average.

    assist_forces: (T, 3) linear force vectors in newtons (the force part only, not torques) or
    (T,) magnitudes; mass: the humanoid's total mass in kg.
    """
    f = np.asarray(assist_forces, dtype=float)
    if f.ndim == 2 and f.shape[1] == 3:
        f = np.linalg.norm(f, axis=1)
    elif f.ndim != 1:
        raise ValueError(f"assist_forces must have shape (T, 3) or (T,), got {f.shape}")
    if f.size == 0:
        raise ValueError("assist_forces is empty")
    if not np.isfinite(f).all():
        raise ValueError("assist_forces contain NaN or infinite values")
    return float(np.abs(f).mean() / (_positive(mass, "mass") * _positive(g, "g")))
