"""Reference repair: what the kinematic input asks for that a body on a floor cannot do.

Motion capture and the FCRBM's output both let feet do what rigid feet on a rigid floor cannot:
a heel "lands" while still moving forward at several metres per second (the recorded foot was a
little higher than the model's, or rolled), a planted foot slides, a foot dips below the floor.
Tracked literally, a landing foot that fast brakes the whole body through friction. The tracking
controller therefore follows a repaired reference and the metrics report the difference:

* optionally (``RepairConfig.pose_smoothing_s``) a whole Motion's pose is smoothed over time
  first, by a Gaussian of a couple of frames (``smooth_pose``; balance mode, not on a live
  stream), which softens every fast motion of the reference: generated walks fall less, recorded
  ones survive fewer pushes;
* a swing foot that moves fast in the floor plane is lifted, so it touches down only once it has
  slowed, and a fast one keeps a minimum clearance (recorded swings skim the floor by
  millimetres, and a toe that catches it trips the body) (``swing_lift``); the PD and assist
  modes, which track joint angles, get the clearance part frame by frame as an inverse-kinematics
  lift of the target pose (:class:`SwingClearance`);
* where the planted feet are below the floor the whole reference is raised to it
  (``floor_lift``; a push-off toe dipping deeper is not a reason to lift the body);
* which foot the reference stands on (``planted_feet``: near the floor and slow) decides which
  contacts the balance QP may lean on;
* a planted foot stands flat on the floor: each stance is rolled, about the foot's lowest point,
  by the one rotation that flattens its mid-stance soles, then moved vertically until that
  point touches the floor, by inverse kinematics on the leg, the corrections fading in before
  each stance and out after it (``flatten_rotations``, ``plant_offsets``; balance mode on a
  whole Motion, not on a live stream; only box feet are turned, as only a box has a sole
  face);
* the centre of mass of a whole Motion is re-planned so that the centre of pressure it needs
  (linear inverted pendulum) lies under the sole corners that touch the floor: the pelvis moves
  by a few millimetres to 2 cm in the floor plane, the feet stay where they were by leg IK
  (``RepairConfig.com_shift``, physics/centroidal.py; balance mode, not on a live stream);
* a foot that touches keeps its contact where it landed: the balance QP holds every contact point
  of a standing foot still (physics/balance.py), whatever the reference's foot does;
* optionally (``RepairConfig.foot_lock``) the reference itself stops sliding: while it plants a
  foot, that foot is held where it landed by inverse kinematics on the leg, and during the
  following swing the correction fades out (``foot_lock_offsets``, ``lock_feet``).

The metrics (physics/metrics.py) compare the physics output with the kinematic input as given,
so what the repair changed shows there (MPJPE, foot sliding, penetration).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.ndimage import gaussian_filter1d, uniform_filter1d

from physics.centroidal import CopShiftConfig


@dataclass
class RepairConfig:
    """Thresholds of the repair; metres, seconds, m/s.

    lift_gain (s): metres of lift per m/s of a swing foot's floor-plane speed above lift_speed;
    lift_max caps the lift; min_clearance: the least clearance of a foot moving faster than
    clear_speed. The defaults were tuned together with BalanceConfig's on recorded walks.
    """

    lift_gain: float = 0.019636
    lift_speed: float = 0.5
    lift_max: float = 0.05
    min_clearance: float = 0.032294
    clear_speed: float = 1.5
    # The reference plants a foot when its geoms are this close to the floor (m) and it moves
    # slower than plant_speed (m/s) in the floor plane.
    plant_height: float = 0.02
    plant_speed: float = 1.0
    # A foot that touches within early_landing_s of the reference's landing, the reference's
    # foot lower than early_landing_height, has landed.
    early_landing_s: float = 0.104844
    early_landing_height: float = 0.05
    # Planted feet below the floor: the body is raised by the depth, smoothed over
    # floor_window_s seconds so the lift never jerks.
    floor_window_s: float = 0.1
    # Foot lock: hold a planted reference foot where it landed (IK on the leg), the floor-plane
    # correction at most lock_limit metres (a leg reaches only so far), lock_iterations
    # damped least-squares steps per frame. Off by default: on recorded Bandai walks and the
    # default checkpoint's walk it did not improve survival (it shortened it on two of three)
    # nor the physics output's sliding, which the balance QP already holds down; on the 26
    # generated walks of bench_balance.py --generated, after stance anchoring, 186 falls against
    # 187 (187 with lock_limit 0.3).
    foot_lock: bool = False
    lock_limit: float = 0.15
    lock_iterations: int = 4
    lock_damping: float = 1e-3
    # Planted feet onto the floor: the reference's planted foot is moved vertically by leg IK so
    # its lowest point touches the floor (at most plant_limit m), the correction faded in and out
    # over plant_fade_s around each stance. Why: posed on this body, recorded Bandai walks plant
    # the left foot above the floor (median over a take's planted frames 0-0.8 cm in dataset-2,
    # 0.3-1.0 cm in dataset-1; the right one at 0), and a foot the plan holds in the air never
    # takes the body's weight.
    plant_feet: bool = True
    plant_limit: float = 0.03
    plant_fade_s: float = 0.1
    # With plant_feet, each stance of a foot is first rolled flat about the foot's lowest point
    # (foot box and toes) by one rotation: the mean of what would flatten its frames whose sole
    # is tilted less than flat_max_deg (mid-stance; a heel strike or a push-off tilts more).
    # Why: posed on this body, the right foot of recorded Bandai walks stands on its toe box in
    # mid-stance, its sole tilted about 3 degrees and its heel 0.2-0.7 cm up (median over such
    # frames), so its only support is 18-21 cm ahead of the ankle.
    # Other flattenings measured on the 26 generated walks of bench_balance.py --generated (187
    # falls as shipped), whose planted soles stand on an edge in up to half their frames
    # (bench_reference.py): every planted frame turned flat on its own, 376 falls (the heel-to-
    # toe roll is gone); a stance with no flat frame turned by the mean of its flattest ones,
    # 247; such a stance's sideways roll alone levelled, 174, but on the 198 recorded runs of
    # balance_settings.txt 176 without a fall against 183; frames standing on the heel's edge
    # turned flat one by one, 195.
    flat_max_deg: float = 6.0
    # Centre of mass re-planned so the centre of pressure it needs lies inside the feet that
    # touch (physics/centroidal.py): the pelvis shifted in the floor plane, the feet kept where
    # they were by leg IK. Balance mode on a whole Motion only (it looks ahead). Why: posed on
    # this body, the linear-inverted-pendulum centre of pressure of recorded Bandai walks lies
    # outside the touching soles by a mean 0.1-8 cm per take (fast walks the most); shifts of
    # 0.3-2 cm bring it inside. On 198 runs of the 22 walks of
    # benchmarks/results/balance_settings.txt: 130 without a fall instead of 112, 88 falls
    # instead of 108, MPJPE (median of nine starts' medians) 12.4 cm instead of 12.7.
    com_shift: bool = True
    com_shift_config: CopShiftConfig = field(default_factory=CopShiftConfig)
    # The whole Motion's pose smoothed over time before anything else (smooth_pose): a Gaussian of
    # pose_smoothing_s seconds' standard deviation on the local joint rotations and translations (0:
    # off, the default). Balance mode on a whole Motion, not on a live stream. It softens every fast
    # motion of the reference by a couple of frames. On the 26 generated walks of bench_balance.py
    # --generated (20 s) at 2 frames (0.067 s) the walker's capture point stayed nearer the
    # reference's in 19 of them (median capture-point error 2.5 cm lower per walk; Wilcoxon p =
    # 0.007); they fell 162 times instead of 187 (from start frames 7 and 15: 187 and 167 against
    # 188 and 199; 60 s each: 568 against 603, 4 of 26 without a fall against 3); 1.5 frames: 20 of
    # 26 lower (1.3 cm), 183 falls; 3 frames: 15 (1.1 cm, p = 0.24), 162 falls. Off by default
    # because it costs recorded walks, whose capture needs no smoothing, their push recovery: on the
    # 22 recorded walks of tracking_table.txt from start frames 0, 7 and 15, 59 of 66 runs without a
    # fall against 61 and 100 of 132 pushes (150 N) survived against 119 (from start 0 alone: 32 of
    # 44 against 41); over the nine start frames of balance_settings.txt, 178 of 198 runs without a
    # fall against 183. Why it helps the generated walks is not settled: they are no jerkier than
    # the recorded ones (RMS second difference of the joint rotations over a walk: median 2.1
    # against 2.4 degrees per frame^2; the smoothing turns their joints by an RMS 1.9 against 2.3
    # degrees), and neither half of the body smoothed alone does it (the legs only: the
    # capture-point error lower in 13 of 26, p = 0.31, 158 falls; the rest only: 10 of 26, 208
    # falls). Smoothing only the reference's derived accelerations instead (1.5 and 3 frames) left
    # the generated walks' falls at 180 and 185, and smoothing the stance anchoring's offsets
    # (physics/anchor.py; 2 and 4 frames) at 192 and 208. Re-measured December 23 on the current
    # controller (generated_balance_smoothed.txt): 2 frames 112 falls against 122, 11 of 26 walks
    # without one against 8, the capture point nearer in 17 of 26 (p = 0.11).
    pose_smoothing_s: float = 0.0

    def __post_init__(self):
        for name in ("lift_gain", "lift_speed", "lift_max", "min_clearance", "clear_speed",
                     "plant_height", "plant_speed", "early_landing_s", "early_landing_height",
                     "floor_window_s", "lock_limit", "lock_iterations", "lock_damping",
                     "plant_limit", "plant_fade_s", "flat_max_deg", "pose_smoothing_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"RepairConfig.{name} must be a non-negative number, got {v}")


def smooth_pose(rotations: np.ndarray, translations: np.ndarray, sigma: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """A pose sequence smoothed over time by a Gaussian of ``sigma`` frames (standard deviation;
    0 returns copies): local joint rotations (T, J, 4) unit quaternions, each joint's made
    sign-continuous over time (q and -q are one rotation) before it is filtered and
    renormalised, and translations (T, J, 3). The ends are extended with their first and last
    frame, so a held pose stays held."""
    rotations = np.asarray(rotations, dtype=float)
    translations = np.asarray(translations, dtype=float)
    if rotations.ndim != 3 or rotations.shape[2] != 4 or translations.shape != (
            rotations.shape[0], rotations.shape[1], 3):
        raise ValueError(f"smooth_pose needs rotations (T, J, 4) and translations (T, J, 3), "
                         f"got {rotations.shape} and {translations.shape}")
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"smooth_pose: sigma must be a number of frames >= 0, got {sigma}")
    q = rotations.copy()
    if sigma == 0 or len(q) < 2:
        return q, translations.copy()
    # Each frame's sign follows its predecessor's, so the filter never averages q with -q.
    flips = np.sum(q[1:] * q[:-1], axis=-1) < 0                       # (T-1, J)
    sign = np.where(np.cumsum(flips, axis=0) % 2 == 1, -1.0, 1.0)
    q[1:] *= sign[..., None]
    q = gaussian_filter1d(q, sigma, axis=0, mode="nearest")
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q, gaussian_filter1d(translations, sigma, axis=0, mode="nearest")


def swing_lift(sole_vel: np.ndarray, clearance: np.ndarray, config: RepairConfig,
               up: int = 2) -> np.ndarray:
    """(F,) metres to raise each swing foot's target.

    Two reasons, the larger wins: a foot whose lowest point moves fast in the floor plane is
    lifted in proportion to that speed (it lands once slow), and a foot that moves faster than
    ``clear_speed`` keeps at least ``min_clearance`` under its lowest point (recorded swings
    skim the floor by millimetres, and a toe that catches it trips the body); the second fades
    in between ``lift_speed`` and ``clear_speed`` so a slowing foot can land.

    sole_vel: (F, 3) m/s and clearance (F,) m of the reference's feet; ``up``: vertical axis.
    """
    speed = planar_speed(sole_vel, up)
    by_speed = config.lift_gain * (speed - config.lift_speed)
    # ufuncs rather than np.clip: this runs a hundred times a simulated second on two feet.
    fade = np.minimum(np.maximum((speed - config.lift_speed)
                                 / max(config.clear_speed - config.lift_speed, 1e-9), 0.0), 1.0)
    by_clearance = fade * (config.min_clearance - np.asarray(clearance, float))
    return np.minimum(np.maximum(np.maximum(by_speed, by_clearance), 0.0), config.lift_max)


_PLANE = {0: (1, 2), 1: (0, 2), 2: (0, 1)}     # the floor plane's axes for each up axis


def planar_speed(vel: np.ndarray, up: int = 2) -> np.ndarray:
    """(F,) floor-plane speeds of (F, 3) velocities."""
    v = np.asarray(vel, dtype=float)
    a, b = _PLANE[up]
    return np.hypot(v[:, a], v[:, b])


def planted_feet(ref, config: RepairConfig, up: int = 2) -> np.ndarray:
    """(F,) bool: the reference stands on each foot (close to the floor and slow).

    ref: a ReferenceState with foot_clearance (F,) and sole_vel (F, 3), the velocity of the
    foot's lowest point (during push-off the ankle moves fast while the toes stay put).
    """
    return ((np.asarray(ref.foot_clearance) < config.plant_height)
            & (planar_speed(ref.sole_vel, up) < config.plant_speed))


def floor_lift(clearance: np.ndarray, sole_speed: np.ndarray, fps: float,
               config: RepairConfig) -> np.ndarray:
    """(T,) metres to raise a reference whose planted feet are below the floor.

    clearance: (T, F) signed distance of each foot's lowest point to the floor, metres
    (negative: below it); sole_speed: (T, F) floor-plane speed of that point, m/s. In each frame
    the body is raised by the depth of the *shallowest* planted foot (a foot pushing off may dip
    its toe deeper while the other stands correctly: that is for the physics to stop, not a
    reason to lift the body), then averaged over ``floor_window_s`` so the lift changes smoothly.
    """
    c = np.asarray(clearance, dtype=float)
    v = np.asarray(sole_speed, dtype=float)
    if c.ndim != 2 or v.shape != c.shape:
        raise ValueError(f"clearance and sole_speed must have the same shape (T, F), got "
                         f"{c.shape} and {v.shape}")
    planted = (c < config.plant_height) & (v < config.plant_speed)
    highest = np.where(planted, c, -np.inf).max(axis=1)
    depth = np.where(np.isfinite(highest), np.clip(-highest, 0.0, None), 0.0)
    n = max(1, int(round(config.floor_window_s * fps)))
    return uniform_filter1d(depth, size=n, mode="nearest")


def plant_offsets(clearance: np.ndarray, planted: np.ndarray, fps: float,
                  config: RepairConfig) -> np.ndarray:
    """(T, F) vertical corrections (m) that put each planted foot's lowest point on the floor.

    clearance: (T, F) signed distance of each reference foot's lowest point to the floor (m);
    planted: (T, F) bool. On planted frames the correction is ``-clearance`` (down for a foot
    that hovers, up for one below the floor), clipped to ``config.plant_limit``; outside them it
    fades linearly from the nearest stance's edge value to zero over ``config.plant_fade_s``, so
    a swing foot comes down onto the floor rather than jumping there.
    """
    c = np.asarray(clearance, dtype=float)
    pl = np.asarray(planted, dtype=bool)
    if c.ndim != 2 or pl.shape != c.shape:
        raise ValueError(f"clearance and planted must have the same shape (T, F), got {c.shape} "
                         f"and {pl.shape}")
    lim = config.plant_limit
    values = np.where(pl, np.clip(-c, -lim, lim), 0.0)
    return fade_around_stances(values[..., None], pl, fps, config.plant_fade_s)[..., 0]


def flatten_rotations(sole_up: np.ndarray, planted: np.ndarray, fps: float,
                      config: RepairConfig) -> np.ndarray:
    """(T, F, 3) world rotation vectors that turn each planted foot's sole flat on the floor.

    sole_up: (T, F, 3) unit normal of each foot's sole (the foot box's bottom face, pointing
    up), in world coordinates with z up; planted: (T, F) bool. One rotation per stance (a run of
    planted frames): the mean of the rotations that would turn its flat frames' soles, those
    tilted by less than ``config.flat_max_deg``, flat; so a constant tilt of the recorded foot
    against this body's is taken out and the roll from heel to toe keeps its shape. A stance
    without a flat frame is left alone. Faded in and out around each stance over
    ``config.plant_fade_s``.
    """
    n = np.asarray(sole_up, dtype=float)
    pl = np.asarray(planted, dtype=bool)
    if n.ndim != 3 or n.shape[2] != 3 or pl.shape != n.shape[:2]:
        raise ValueError(f"sole_up must be (T, F, 3) and planted (T, F), got {n.shape} and "
                         f"{pl.shape}")
    # n x (0, 0, 1), written out: np.cross costs more than the rest of the function on a live
    # stream's few frames.
    axis = np.stack([n[..., 1], -n[..., 0], np.zeros(n.shape[:-1])], axis=-1)
    sin = np.linalg.norm(axis, axis=-1)
    tilt = np.arctan2(sin, n[..., 2])
    turn = axis * (tilt / np.maximum(sin, 1e-12))[..., None]
    flat = pl & (np.degrees(tilt) < config.flat_max_deg)
    out = np.zeros_like(turn)
    for f in range(n.shape[1]):
        for a, b in _runs(pl[:, f]):
            k = flat[a:b, f]
            if k.any():
                out[a:b, f] = turn[a:b, f][k].mean(axis=0)
    return fade_around_stances(out, pl, fps, config.plant_fade_s)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in a (T,) bool array."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2]))


def fade_around_stances(values: np.ndarray, planted: np.ndarray, fps: float,
                        fade_s: float) -> np.ndarray:
    """(T, F, k) ``values`` (zero off the planted frames) carried from each stance's first and
    last frame into the swing on either side, fading linearly to zero over ``fade_s``; where the
    fades of two stances overlap (a short swing) the larger one holds."""
    v = np.asarray(values, dtype=float)
    pl = np.asarray(planted, dtype=bool)
    if pl.ndim != 2 or v.ndim != 3 or v.shape[:2] != pl.shape:
        raise ValueError(f"values must be (T, F, k) and planted (T, F), got {v.shape} and "
                         f"{pl.shape}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    T, F = pl.shape
    n = max(1, int(round(fade_s * fps)))
    ramp = (1.0 - np.arange(1, n + 1) / (n + 1))[:, None]
    out = v.copy()
    for f in range(F):
        for a, b in _runs(pl[:, f]):
            after = slice(b, min(T, b + n))            # fading away from the last frame
            before = slice(max(0, a - n), a)           # and towards the first
            for k, seg in ((after, ramp[:after.stop - after.start] * v[b - 1, f]),
                           (before, ramp[:a - before.start][::-1] * v[a, f])):
                cur = out[k, f]
                stronger = np.linalg.norm(seg, axis=-1) > np.linalg.norm(cur, axis=-1)
                out[k, f] = np.where((stronger & ~pl[k, f])[:, None], seg, cur)
    return out


def foot_lock_offsets(sole_vel: np.ndarray, planted: np.ndarray, fps: float, limit: float,
                      up: int = 2) -> np.ndarray:
    """(T, F, 3) floor-plane corrections that keep each planted foot from sliding.

    sole_vel: (T, F, 3) velocity (m/s) of the material point at each reference foot's lowest
    point (a foot rolling from heel to toe has none there, a sliding one has); planted: (T, F)
    bool. During a stance interval (consecutive planted frames) the correction undoes the
    slide accumulated since the interval's first frame (a rigid shift of the foot); over the
    swing that follows it fades linearly to zero at the next landing (where the correction
    starts from zero again), so the corrected path has no jumps. The vertical component (axis
    ``up``) is left alone; each correction is clipped to ``limit`` metres.
    """
    p = np.asarray(sole_vel, dtype=float)
    pl = np.asarray(planted, dtype=bool)
    if p.ndim != 3 or p.shape[2] != 3 or pl.shape != p.shape[:2]:
        raise ValueError(f"sole_vel must be (T, F, 3) and planted (T, F), got {p.shape} and "
                         f"{pl.shape}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    T, F, _ = p.shape
    off = np.zeros_like(p)
    for f in range(F):
        runs = _runs(pl[:, f])
        for (a, b), nxt in zip(runs, [r[0] for r in runs[1:]] + [T]):
            # Slide since landing: the frames' mean velocities between consecutive frames.
            step = 0.5 * (p[a:b - 1, f] + p[a + 1:b, f]) / fps
            off[a + 1:b, f] = -np.cumsum(step, axis=0)
            # Fade out over the swing that follows, reaching zero where the next stance begins.
            n = nxt - (b - 1)
            if n > 1:
                ramp = 1.0 - np.arange(1, n) / n
                off[b:nxt, f] = ramp[:, None] * off[b - 1, f]
        off[:, f, up] = 0.0
    norm = np.linalg.norm(off, axis=-1, keepdims=True)
    return np.where(norm > limit, off * (limit / np.maximum(norm, 1e-12)), off)


def lock_feet(model, qpos: np.ndarray, feet: list[int], leg_dofs: list[np.ndarray],
              offsets: np.ndarray, config: RepairConfig, data=None,
              rotations: np.ndarray | None = None) -> np.ndarray:
    """(T, nq) ``qpos`` with each foot body moved by ``offsets`` (T, F, 3) and turned by
    ``rotations`` (T, F, 3 world rotation vectors; None: orientation kept), by damped least
    squares on that foot's ``leg_dofs`` (MuJoCo's Jacobians); the rest of the body is untouched.
    Frames with no correction are copied as they are. Where the leg cannot reach, the foot gets
    as close as the damping allows (best effort, never a jump elsewhere).
    ``data``: an MjData of ``model`` to work in (a caller that repairs every frame keeps one).
    """
    q = np.array(qpos, dtype=float)
    d = mujoco.MjData(model) if data is None else data
    F = len(feet)
    # Each foot's dofs as a column mask: the feet's sets are disjoint, so one batched damped
    # least-squares step serves all feet of a frame (the per-foot loop was the repair's cost).
    mask = np.zeros((F, 1, model.nv))
    for f, cols in enumerate(leg_dofs):
        mask[f, 0, cols] = 1.0
    moved = np.any(offsets != 0.0, axis=-1)
    turned = (np.any(rotations != 0.0, axis=-1) if rotations is not None
              else np.zeros_like(moved))
    # (frame, foot) pairs to solve; all frames take each damped least-squares step together, so
    # the small linear solves go to LAPACK in one batch instead of one call per frame.
    ft, ff = np.nonzero(moved | turned)
    frames = np.unique(ft)
    if len(ft) == 0:
        return q
    n = len(ft)
    pos = np.empty((n, 3))
    quat = np.empty((n, 4))
    J = np.zeros((n, 6, model.nv))
    E = np.empty((n, 6))
    rerr = np.zeros(3)
    turn = np.zeros(4)
    damping = config.lock_damping * np.eye(6)
    M = mask[ff]
    first = np.searchsorted(ft, frames)          # each frame's first pair
    last = np.r_[first[1:], n]
    for it in range(int(config.lock_iterations)):
        for t, a, b in zip(frames, first, last):
            d.qpos[:] = q[t]
            mujoco.mj_kinematics(model, d)
            mujoco.mj_comPos(model, d)      # the Jacobians need cdof
            for i in range(a, b):
                body = feet[ff[i]]
                if it == 0:                 # the targets, from the frame as given
                    pos[i] = d.xpos[body] + offsets[t, ff[i]]
                    quat[i] = d.xquat[body]
                    if turned[t, ff[i]]:
                        r = rotations[t, ff[i]]
                        angle = float(np.linalg.norm(r))
                        mujoco.mju_axisAngle2Quat(turn, r / angle, angle)
                        mujoco.mju_mulQuat(quat[i], turn, d.xquat[body])
                mujoco.mj_jacBody(model, d, J[i, :3], J[i, 3:], body)
                mujoco.mju_subQuat(rerr, quat[i], d.xquat[body])
                E[i, :3] = pos[i] - d.xpos[body]
                E[i, 3:] = d.xmat[body].reshape(3, 3) @ rerr
        Jm = J * M
        x = np.linalg.solve(Jm @ Jm.transpose(0, 2, 1) + damping, E[..., None])[..., 0]
        step = np.einsum("kin,ki->kn", Jm, x)
        for t, a, b in zip(frames, first, last):
            mujoco.mj_integratePos(model, q[t], step[a:b].sum(axis=0), 1.0)
    return q


# --------------------------------------------------------------------------------------------
# Feet of a humanoid built by physics.mjcf


def leg_dofs(model: mujoco.MjModel, feet: list[int]) -> list[np.ndarray]:
    """Per foot, the dofs of the bodies between the root and the foot, the foot's own included
    (the root's free joint excluded)."""
    root = int(model.jnt_bodyid[0])
    out = []
    for b in feet:
        chain, k = [], int(b)
        while k != root and k > 0:
            chain.append(k)
            k = int(model.body_parentid[k])
        out.append(np.array([i for i in range(6, model.nv) if model.dof_bodyid[i] in chain], int))
    return out


def toe_bodies(model: mujoco.MjModel, feet: list[int]) -> list[tuple[int, np.ndarray, int]]:
    """Per foot, its toes: (body id, that body's dofs, its first geom), the child body of the foot
    that has a geom; an empty list when some foot has none."""
    out = []
    for b in feet:
        kids = [g for g in range(model.ngeom)
                if model.body_parentid[model.geom_bodyid[g]] == b and model.geom_bodyid[g] != b]
        if not kids:
            return []
        tb = int(model.geom_bodyid[kids[0]])
        out.append((tb, np.flatnonzero(model.dof_bodyid == tb), kids[0]))
    return out


def subtree_geoms(model: mujoco.MjModel, body: int) -> list[int]:
    """Geoms of ``body`` and of every body below it."""
    out = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        while b > 0 and b != body:
            b = int(model.body_parentid[b])
        if b == body:
            out.append(g)
    return out


# The four corners of a box's sole face: a foot box's own z axis is its sole's normal.
_SOLE_SIGNS = np.array([[sx, sy, -1.0] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)])


def sole_face_corners(pos: np.ndarray, mat: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(..., B, 4, 3) world corners of the sole faces of B boxes at world positions
    ``pos`` (..., B, 3) with orientations ``mat`` (..., B, 9, MuJoCo's row-major geom_xmat)
    and half-sizes ``size`` (B, 3)."""
    local = _SOLE_SIGNS[None] * np.asarray(size)[:, None, :]                 # (B, 4, 3)
    R = np.asarray(mat).reshape(*np.shape(mat)[:-1], 3, 3)
    return np.asarray(pos)[..., None, :] + np.einsum("...bij,bkj->...bki", R, local)


def sole_boxes(model: mujoco.MjModel, geoms: list[int]) -> list[int]:
    """The box geoms among ``geoms`` (a foot's), whose sole faces can lie flat on a floor."""
    return [g for g in geoms if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]


def clearance(model: mujoco.MjModel, data: mujoco.MjData, geoms: list[int],
              floor: list[int], distmax: float = 1.0):
    """The lowest point of ``geoms`` over the ``floor`` geoms (needs ``data``'s kinematics).

    Returns (signed distance in m, negative for penetration and capped at ``distmax``; the geom
    it lies on; (3,) its world position).
    """
    best, best_g, point = distmax, geoms[0], data.geom_xpos[geoms[0]].copy()
    fromto = np.zeros(6)
    for g in geoms:
        for w in floor:
            dist = mujoco.mj_geomDistance(model, data, g, w, distmax, fromto)
            if dist < best:
                best, best_g, point = dist, g, fromto[:3].copy()
    return best, best_g, point


def sole_motion(model: mujoco.MjModel, data: mujoco.MjData, foot_geoms: list[list[int]],
                floor: list[int], q_from: np.ndarray, q_to: np.ndarray, fps: float,
                qvel: np.ndarray, jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((F,) clearance of each foot's lowest point in the pose ``q_to``, (F, 3) the velocity of
    that point of the foot, a material point, going from ``q_from`` to ``q_to`` in 1/``fps`` s).

    foot_geoms: per foot its geoms (:func:`subtree_geoms`); floor: the floor's geoms. ``data``
    is left posed at ``q_to`` (kinematics and centres of mass computed); ``qvel`` (nv,) and
    ``jac`` (3, nv) are the caller's scratch arrays (this runs every frame).
    """
    mujoco.mj_differentiatePos(model, qvel, 1.0 / fps, q_from, q_to)
    data.qpos[:] = q_to
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    F = len(foot_geoms)
    low, vel = np.zeros(F), np.zeros((F, 3))
    for f in range(F):
        low[f], g, point = clearance(model, data, foot_geoms[f], floor)
        mujoco.mj_jac(model, data, jac, None, point, model.geom_bodyid[g])
        vel[f] = jac @ qvel
    return low, vel


def foot_bodies(model: mujoco.MjModel, sole_geoms: list[str]) -> list[int]:
    """Body ids of the feet: per group of connected sole-geom bodies (foot and toes), the one
    nearest the root. Raises ValueError when the model has no sole geoms."""
    bodies = sorted({int(model.geom_bodyid[model.geom(g).id]) for g in sole_geoms})
    if not bodies:
        raise ValueError("the humanoid names no sole geoms: balance and foot repair need feet")
    feet = [b for b in bodies if int(model.body_parentid[b]) not in bodies]
    return sorted(feet)


class SwingClearance:
    """Frame by frame, the target pose with every fast swing foot lifted clear of the floor.

    Why: a recorded swing foot skims the floor by a centimetre or two, and the humanoid's toe
    box, thicker and longer than a real toe, dips up to 1.4 cm below the floor in the swings of
    dataset-2_walk_normal_001 when posed as recorded. Tracked joint by joint, the swing toe then
    strikes the floor while moving fast: on that walk, once per stride, up to 1,800 N on the
    swinging toe, the body thrown 7 cm up, the stance foot off the floor and the swing foot
    40-49 cm from its target.

    For each foot, the lowest point of its geoms (toes included) in the target pose and that
    point's floor-plane speed from the previous target (causal, so a live stream works) give the
    lift of :func:`swing_lift` with ``config``; a lifted foot body is raised that much, its
    orientation kept, by :func:`lock_feet` on its leg. A slow foot (landing or planted) is never
    lifted. The metrics still compare with the reference as given.
    """

    def __init__(self, model: mujoco.MjModel, sole_geoms: list[str], config: RepairConfig):
        self.model, self.config = model, config
        self.feet = foot_bodies(model, sole_geoms)
        self.legs = leg_dofs(model, self.feet)
        self.geoms = [subtree_geoms(model, b) for b in self.feet]
        self.floor = [g for g in range(model.ngeom) if model.geom_bodyid[g] == 0]
        self._data = mujoco.MjData(model)
        self._v = np.zeros(model.nv)
        self._jac = np.zeros((3, model.nv))

    def __call__(self, q_from: np.ndarray, q_to: np.ndarray, fps: float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """(nq,) ``q_to`` with its fast swing feet lifted, and (F,) each foot's lift in metres.

        q_from, q_to: (nq,) the previous target (as repaired) and the new one, ``fps`` apart.
        """
        m, d = self.model, self._data
        low, vel = sole_motion(m, d, self.geoms, self.floor, q_from, q_to, fps, self._v,
                               self._jac)
        F = len(self.feet)
        lift = swing_lift(vel, low, self.config)
        if not np.any(lift > 0):
            return q_to, lift
        offsets = np.zeros((1, F, 3))
        offsets[0, :, 2] = lift
        return lock_feet(m, q_to[None], self.feet, self.legs, offsets, self.config, d)[0], lift
