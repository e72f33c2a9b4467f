"""Reference states for the balance controller: the kinematic target at any instant.

A whole Motion is known in advance (:class:`MotionReference`): its velocities and
accelerations are central differences, its centre of mass and feet come from the model's own
kinematics, and it is repaired where a body on a floor could not follow it (planted feet flat on
the floor, the centre of mass re-planned so its centre of pressure lies under the feet: see
:mod:`physics.repair` and :mod:`physics.centroidal`). A live pose stream is known one frame
ahead (:class:`StreamReference`), so the repairs that look ahead are off for it.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from physics.centroidal import SupportCheck, cop_shift, lipm_cop, sole_support, support_check
from physics.planting import StreamPlanting, keep_only
from physics.repair import (RepairConfig, clearance, floor_lift, foot_lock_offsets,
                            flatten_rotations, leg_dofs, lock_feet, plant_offsets, sole_boxes,
                            sole_face_corners, subtree_geoms, toe_bodies)

log = logging.getLogger(__name__)


@dataclass
class ReferenceState:
    """The kinematic target at one instant, in MuJoCo's coordinates.

    qpos (nq,), qvel (nv,), qacc (nv,): the reference's generalised coordinates and derivatives;
    com, com_vel, com_acc (3,): its centre of mass.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    qacc: np.ndarray
    com: np.ndarray
    com_vel: np.ndarray
    com_acc: np.ndarray
    # Feet (F in the controller's order): world pose, velocity and acceleration; None: no tasks.
    foot_pos: np.ndarray | None = None
    foot_vel: np.ndarray | None = None
    foot_acc: np.ndarray | None = None
    foot_quat: np.ndarray | None = None     # (F, 4) w, x, y, z
    foot_angvel: np.ndarray | None = None
    foot_angacc: np.ndarray | None = None
    foot_clearance: np.ndarray | None = None   # (F,) m from the foot's geoms to the floor
    sole_vel: np.ndarray | None = None         # (F, 3) velocity of the foot's lowest point
    time_to_plant: np.ndarray | None = None    # (F,) s until the reference plants each foot


class MotionReference:
    """Reference states sampled at any time from frames of ``qpos`` at a fixed rate.

    qpos: (T, nq) frames in MuJoCo's coordinates; velocities and accelerations are central finite
    differences (``mj_differentiatePos``), the centre of mass and the feet come from the model's
    own kinematics. Between frames, positions are interpolated on the configuration manifold and
    derivatives linearly; past the last frame the reference holds it. The per-frame arrays are
    read at construction into the interpolation table: change ``qpos`` and call
    ``_kinematics()`` again rather than editing them in place.

    pose_cache: a dict the caller keeps to reuse each pose's own kinematics (:meth:`_pose`)
    across references that share frames (qpos bytes -> its kinematics; the caller trims it);
    like: an earlier reference of the same model and feet whose model-derived tables (and
    scratch MjData) this one shares. Both serve a live stream, which builds a reference per
    frame over a window of mostly the same frames. lift False: frames already lifted out of the
    floor (a planted stream's, :mod:`physics.planting`) are taken as they are.
    """

    def __init__(self, model: mujoco.MjModel, qpos: np.ndarray, fps: float, feet: list[int],
                 repair: RepairConfig | None = None, pose_cache: dict | None = None,
                 like: "MotionReference | None" = None, lift: bool = True):
        qpos = np.asarray(qpos, dtype=float)
        if qpos.ndim != 2 or qpos.shape[1] != model.nq or len(qpos) < 2:
            raise ValueError(f"reference qpos must have shape (T >= 2, {model.nq}), got "
                             f"{qpos.shape}")
        if not np.all(np.isfinite(qpos)):
            raise ValueError("reference qpos contain NaN or infinite values")
        self.model, self.fps, self.feet = model, float(fps), list(feet)
        self.repair = repair = repair or RepairConfig()
        if like is not None and (like.model is not model or like.feet != self.feet):
            raise ValueError("like: a MotionReference of the same model and feet")
        if like is None:
            self._foot_geoms = [subtree_geoms(model, b) for b in self.feet]
            self._sole_geom = [next((g for g in gs if model.geom_bodyid[g] == b), gs[0])
                               for b, gs in zip(self.feet, self._foot_geoms)]
            self._legs = leg_dofs(model, self.feet)
            self._toes = toe_bodies(model, self.feet)
            # A sole's normal is a box's own z axis; feet of other shapes are planted, not turned.
            boxes = self._sole_geom + [t[2] for t in self._toes]
            self._flatten = all(model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX for g in boxes)
            self._floor_geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == 0]
            self._boxes = np.array([g for gs in self._foot_geoms for g in sole_boxes(model, gs)],
                                   int)
            self._root = int(model.jnt_bodyid[0])
            self._data = mujoco.MjData(model)
            self._layout = self._pose_layout()
        else:
            for name in ("_foot_geoms", "_sole_geom", "_legs", "_toes", "_flatten",
                         "_floor_geoms", "_boxes", "_root", "_data", "_layout"):
                setattr(self, name, getattr(like, name))
        # qpos bytes -> _pose(qpos), for a caller that passes the same poses again (a live
        # stream's window); None: nothing kept.
        self._pose_cache = pose_cache
        self.qpos = qpos.copy()
        self._kinematics(derive=False)
        # Repair: raise the body where the reference's feet dip below the floor (the physics
        # cannot follow them there); the lift is reported as ``floor_lift``.
        self.floor_lift = (floor_lift(self.foot_clearance,
                                      np.linalg.norm(self.sole_vel[..., :2], axis=-1), fps,
                                      repair) if lift else np.zeros(len(qpos)))
        if np.any(self.floor_lift > 0):
            self._raise(self.floor_lift)
        else:
            self._derived()
        # Repair: planted feet stay where they landed (the physics cannot slide them), and rest
        # flat on the floor, neither above nor below it (see RepairConfig).
        self.foot_lock = np.zeros_like(self.foot_pos)
        if repair.foot_lock:
            self.foot_lock = foot_lock_offsets(self.sole_vel, self._planted, fps, repair.lock_limit)
        if repair.plant_feet:
            self._plant_feet()
        elif np.any(self.foot_lock != 0):
            self._move_feet(self.foot_lock)
        # Repair: the pelvis moved in the floor plane so that the centre of pressure the centre
        # of mass needs lies under the feet (physics/centroidal.py), the feet kept in place.
        self.com_shift = np.zeros((len(self.qpos), 2))
        if repair.com_shift:
            self._shift_com()

    def _shift_com(self) -> None:
        """The pelvis moved by the centre-of-mass re-planning's shift (``self.com_shift``,
        (T, 2) m), the feet held where they were."""
        cfg = self.repair.com_shift_config
        wanted = cop_shift(lipm_cop(self.com, self.com_acc), self.com[:, 2],
                           self.supports(cfg.touch_height), self.fps, cfg)
        # The legs that hold the feet carry part of the mass: the pelvis moves further.
        shift = wanted @ np.linalg.inv(self._com_per_pelvis()).T
        # Sub-millimetre moves (the solver's tolerance) are not worth a frame's IK.
        self.com_shift = np.where(np.abs(shift) < 1e-4, 0.0, shift)
        self.qpos[:, :2] += self.com_shift
        back = np.zeros_like(self.foot_pos)
        back[..., :2] = -self.com_shift[:, None, :]
        # A centimetre's translation: two damped least-squares steps hold the feet to
        # millimetres (four cost the repair a fifth more).
        self._move_feet(back, iterations=2)

    def _move_feet(self, offsets: np.ndarray, rotations: np.ndarray | None = None,
                   toes: bool = False, iterations: int | None = None) -> None:
        """Feet (or their toes) moved by (T, F, 3) offsets and turned by world rotation vectors,
        by inverse kinematics (:func:`lock_feet`, ``iterations`` steps instead of the repair's
        ``lock_iterations``); the kinematics recomputed."""
        if not (np.any(offsets != 0) or (rotations is not None and np.any(rotations != 0))):
            return
        if toes:
            bodies, dofs = [t[0] for t in self._toes], [t[1] for t in self._toes]
        else:
            bodies, dofs = self.feet, self._legs
        repair = (self.repair if iterations is None
                  else dataclasses.replace(self.repair, lock_iterations=iterations))
        self.qpos = lock_feet(self.model, self.qpos, bodies, dofs, offsets, repair,
                              rotations=rotations)
        self._kinematics()

    def _plant_feet(self) -> None:
        """Planted feet rolled flat about their lowest point (the foot lock's offsets applied
        with it), their toes turned flat, then moved onto the floor."""
        turn = (flatten_rotations(self.sole_up, self._planted, self.fps, self.repair)
                if self._flatten else np.zeros_like(self.foot_pos))
        arm = self.foot_pos - self.sole_point
        roll = Rotation.from_rotvec(turn.reshape(-1, 3)).apply(arm.reshape(-1, 3))
        self._move_feet(self.foot_lock + roll.reshape(arm.shape) - arm, turn)
        if self._toes and self._flatten:
            # A flat foot box with its toes bent down still stands on the toes.
            turn = flatten_rotations(self.toe_up, self._planted, self.fps, self.repair)
            self._move_feet(np.zeros_like(turn), turn, toes=True)
        # Only now are the soles' heights known.
        down = np.zeros_like(self.foot_pos)
        down[..., 2] = plant_offsets(self.foot_clearance, self._planted, self.fps, self.repair)
        self._move_feet(down)

    def _com_per_pelvis(self, step: float = 0.01) -> np.ndarray:
        """(2, 2) floor-plane shift of the centre of mass per metre of pelvis shift with the
        feet held in place, probed by inverse kinematics on the middle frame."""
        t = len(self.qpos) // 2
        q = np.repeat(self.qpos[t:t + 1], 3, axis=0)
        q[1, 0] += step
        q[2, 1] += step
        back = np.zeros((3, len(self.feet), 3))
        back[1, :, 0] = back[2, :, 1] = -step
        q = lock_feet(self.model, q, self.feet, self._legs, back, self.repair)
        d = mujoco.MjData(self.model)
        root = int(self.model.jnt_bodyid[0])
        com = []
        for qi in q:
            d.qpos[:] = qi
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            com.append(d.subtree_com[root][:2].copy())
        return np.stack([com[1] - com[0], com[2] - com[0]], axis=1) / step

    def supports(self, touch_height: float) -> list:
        """Per frame, the half-planes of the floor polygon under the sole-face corners that are
        within ``touch_height`` of the floor (None where fewer than three touch)."""
        margin = self.repair.com_shift_config.margin
        return [sole_support(corners, touch_height, margin) for corners in self.sole_corners]

    def support_check(self) -> "SupportCheck":
        """How far this (repaired) reference is from what its feet can carry: over the frames
        that plant a foot, how often the touching soles span no polygon and how far outside it
        the linear inverted pendulum's centre of pressure lies (:func:`physics.centroidal.
        support_check`; the touch height of the centre-of-mass re-planning)."""
        return support_check(lipm_cop(self.com, self.com_acc), self.sole_corners,
                             self._planted.any(axis=1),
                             self.repair.com_shift_config.touch_height)

    def _kinematics(self, derive: bool = True) -> None:
        """Derivatives, centre of mass and feet of every frame of ``self.qpos`` (``derive``
        False: not yet what follows from them, :meth:`_derived`)."""
        model, qpos, fps = self.model, self.qpos, self.fps
        T, nv = len(qpos), model.nv
        self.qvel = np.zeros((T, nv))
        for t in range(T):
            t0, t1 = max(t - 1, 0), min(t + 1, T - 1)
            mujoco.mj_differentiatePos(model, self.qvel[t], (t1 - t0) / fps, qpos[t0], qpos[t1])
        self.qacc = _gradient(self.qvel, 1.0 / fps)
        # Frame-to-frame steps on the configuration manifold, for interpolation.
        self._dq = np.zeros((T - 1, nv))
        for t in range(T - 1):
            mujoco.mj_differentiatePos(model, self._dq[t], 1.0, qpos[t], qpos[t + 1])
        cache = self._pose_cache
        if cache is None:
            poses = [self._pose(q) for q in qpos]
        else:
            poses = []
            for q in qpos:
                key = q.tobytes()
                if key not in cache:
                    cache[key] = self._pose(q)
                poses.append(cache[key])
        # One stack of the poses' flat vectors, cut into (T, ...) views: eleven stacks of small
        # arrays were a sixth of a live stream's reference cost.
        table = np.stack(poses)
        (self.com, self.foot_pos, self.foot_quat, self.sole_up, self.toe_up, self.foot_clearance,
         self.sole_point, box_pos, box_mat, J_foot, J_sole) = (
            table[:, a:b].reshape((T,) + shape) for a, b, shape in self._layout)
        vel = np.einsum("tfin,tn->tfi", J_foot, self.qvel)              # (T, F, 6)
        self.foot_vel, self.foot_angvel = vel[..., :3], vel[..., 3:]
        self.sole_vel = np.einsum("tfin,tn->tfi", J_sole, self.qvel)    # (T, F, 3)
        # (T, 4 B, 3) corners of every sole face (the support polygon's candidates).
        self.sole_corners = sole_face_corners(box_pos, box_mat, model.geom_size[self._boxes]
                                              ).reshape(T, -1, 3)
        if derive:
            self._derived()

    def _pose_layout(self) -> list:
        """(start, end, shape) of each part of :meth:`_pose`'s vector, in its order (computed
        once, ``self._layout``)."""
        F, nv, B = len(self.feet), self.model.nv, len(self._boxes)
        shapes = [(3,), (F, 3), (F, 4), (F, 3), (F, 3), (F,), (F, 3), (B, 3), (B, 9),
                  (F, 6, nv), (F, 3, nv)]
        out, i = [], 0
        for shape in shapes:
            n = math.prod(shape)
            out.append((i, i + n, shape))
            i += n
        return out

    def _pose(self, q: np.ndarray) -> np.ndarray:
        """What the kinematics of one pose q (nq,) give, whatever its neighbours, as one flat
        vector (:meth:`_pose_layout`): centre of mass (3,); per foot (F) its body's position (3)
        and quaternion (4), its sole's and toe's up axes (3), its lowest point's clearance and
        position (3); the sole boxes' positions (B, 3) and orientations (B, 9); the foot bodies'
        Jacobians (F, 6, nv) and their lowest points' (F, 3, nv), which turn the frame's
        velocity into theirs."""
        model, d, layout = self.model, self._data, self._layout
        out = np.zeros(layout[-1][1])
        (com, foot_pos, foot_quat, sole_up, toe_up, lowest, point, box_pos, box_mat, J_foot,
         J_sole) = (out[a:b].reshape(shape) for a, b, shape in layout)
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        com[:] = d.subtree_com[self._root]
        foot_pos[:], foot_quat[:] = d.xpos[self.feet], d.xquat[self.feet]
        # The sole's normal: the foot box's own z axis (physics/bodyplan.py builds it flat in
        # the mean stance pose).
        sole_up[:] = d.geom_xmat[self._sole_geom][:, [2, 5, 8]]
        if self._toes:
            toe_up[:] = d.geom_xmat[[t[2] for t in self._toes]][:, [2, 5, 8]]
        for f, b in enumerate(self.feet):
            mujoco.mj_jacBody(model, d, J_foot[f, :3], J_foot[f, 3:], b)
            lowest[f], g, point[f] = clearance(model, d, self._foot_geoms[f], self._floor_geoms)
            mujoco.mj_jac(model, d, J_sole[f], None, point[f], model.geom_bodyid[g])
        box_pos[:], box_mat[:] = d.geom_xpos[self._boxes], d.geom_xmat[self._boxes]
        return out

    def clearance_of(self, q: np.ndarray) -> np.ndarray:
        """(F,) metres each foot's lowest point is above the floor in the pose q (nq,)."""
        a, b, _ = self._layout[5]      # _pose's sixth part: each foot's lowest clearance
        return self._pose(q)[a:b]

    def _raise(self, dz: np.ndarray) -> None:
        """``self.qpos`` raised by dz (T,) m, and its kinematics with it, without recomputing
        them: a vertical translation moves every point of the body by dz and turns nothing, and
        the free joint's linear velocity is in world axes, so its change adds to every point's
        velocity as it is; only heights and vertical velocities change. The same numbers as
        ``_kinematics()`` to rounding (a test checks), at a fraction of its cost (a live stream
        runs this every frame)."""
        T = len(self.qpos)
        self.qpos[:, 2] += dz
        fps = self.fps
        idx = np.arange(T)
        t0, t1 = np.maximum(idx - 1, 0), np.minimum(idx + 1, T - 1)
        dvz = (dz[t1] - dz[t0]) * fps / np.maximum(t1 - t0, 1)
        self.qvel[:, 2] += dvz
        self.qacc = _gradient(self.qvel, 1.0 / fps)
        self._dq[:, 2] += np.diff(dz)
        self.com[:, 2] += dz
        self.foot_pos[..., 2] += dz[:, None]
        self.sole_point[..., 2] += dz[:, None]
        self.sole_corners[..., 2] += dz[:, None]
        # clearance() caps the distance at 1 m.
        self.foot_clearance = np.minimum(self.foot_clearance + dz[:, None], 1.0)
        self.foot_vel[..., 2] += dvz[:, None]
        self.sole_vel[..., 2] += dvz[:, None]
        self._derived()

    def _derived(self) -> None:
        """What follows from the per-frame kinematics: their derivatives, when each foot is next
        planted, and the interpolation table."""
        T, F, fps = len(self.qpos), len(self.feet), self.fps
        dt = 1.0 / fps
        self.com_vel = _gradient(self.com, dt)
        self.com_acc = _gradient(self.com_vel, dt)
        self.foot_acc = _gradient(self.foot_vel, dt)
        self.foot_angacc = _gradient(self.foot_angvel, dt)
        self.duration = (T - 1) / fps
        # Seconds until each foot is next planted (0 while planted; the take's end if never).
        repair = self.repair
        planted = ((self.foot_clearance < repair.plant_height)
                   & (np.linalg.norm(self.sole_vel[..., :2], axis=-1) < repair.plant_speed))
        self._planted = planted
        # The next planted frame at or after each one (the last frame where none is): a running
        # minimum from the end, as a loop over the frames (a live stream's reference is rebuilt
        # every frame, a whole take's five times) would find it.
        frame = np.arange(T, dtype=float)[:, None]
        nxt = np.minimum.accumulate(np.where(planted, frame, float(T - 1))[::-1], axis=0)[::-1]
        self.time_to_plant = (nxt - frame) * dt
        # Everything :meth:`at` interpolates linearly, side by side in one array: one
        # interpolation per query instead of thirteen (queried a hundred times a second).
        parts = [self.qvel, self.qacc, self.com, self.com_vel, self.com_acc, self.foot_pos,
                 self.foot_vel, self.foot_acc, self.foot_angvel, self.foot_angacc,
                 self.foot_clearance, self.sole_vel, self.time_to_plant]
        self._packed = np.concatenate([x.reshape(T, -1) for x in parts], axis=1)
        self._slices, i = [], 0
        for x in parts:
            n = math.prod(x.shape[1:])
            self._slices.append((slice(i, i + n), x.shape[1:]))
            i += n

    def set_time_to_plant(self, seconds: np.ndarray) -> None:
        """Replace :attr:`time_to_plant` (T, F) seconds (a live stream's predicted landings)."""
        seconds = np.asarray(seconds, dtype=float)
        if seconds.shape != self.time_to_plant.shape or not np.all(seconds >= 0):
            raise ValueError(f"time_to_plant must be {self.time_to_plant.shape} seconds >= 0, "
                             f"got shape {seconds.shape}")
        self.time_to_plant = seconds
        sl, _ = self._slices[-1]
        self._packed[:, sl] = seconds

    def at(self, time_s: float) -> ReferenceState:
        f = min(max(float(time_s), 0.0), self.duration) * self.fps    # np.clip: 20 us
        k = min(int(f), len(self.qpos) - 2)
        u = f - k
        q = self.qpos[k].copy()
        mujoco.mj_integratePos(self.model, q, self._dq[k], u)

        row = (1 - u) * self._packed[k] + u * self._packed[k + 1]
        (qvel, qacc, com, com_vel, com_acc, foot_pos, foot_vel, foot_acc, foot_angvel,
         foot_angacc, clearance, sole_vel, to_plant) = [row[sl].reshape(shape)
                                                        for sl, shape in self._slices]
        quat = np.empty((len(self.feet), 4))
        for i in range(len(self.feet)):
            _slerp(self.foot_quat[k, i], self.foot_quat[k + 1, i], u, quat[i])
        return ReferenceState(q, qvel, qacc, com, com_vel, com_acc, foot_pos, foot_vel, foot_acc,
                              quat, foot_angvel, foot_angacc, clearance, sole_vel,
                              None if self.time_to_plant is None else to_plant)


def _gradient(f: np.ndarray, dt: float) -> np.ndarray:
    """``np.gradient(f, dt, axis=0)`` for (T >= 2, ...) arrays: the same formulas in the same
    order (central differences inside, one-sided at the ends), so the same numbers, without its
    argument handling, which was most of its cost on a live stream's windows of a few frames."""
    out = np.empty_like(f)
    out[1:-1] = (f[2:] - f[:-2]) / (2.0 * dt)
    out[0] = (f[1] - f[0]) / dt
    out[-1] = (f[-1] - f[-2]) / dt
    return out


def _slerp(q0: np.ndarray, q1: np.ndarray, u: float, out: np.ndarray | None = None
           ) -> np.ndarray:
    """Spherical interpolation of unit quaternions (w, x, y, z), the short way round; into
    ``out`` (4,) when given."""
    dv = np.zeros(3)
    if q0 @ q1 < 0:
        mujoco.mju_subQuat(dv, -q1, q0)
    else:
        mujoco.mju_subQuat(dv, q1, q0)
    if out is None:
        out = np.empty(4)
    out[:] = q0
    mujoco.mju_quatIntegrate(out, dv, u)
    return out


class LandingPredictor:
    """When each swinging foot of a live stream will land: its lift-off plus the median of the
    stream's last ``memory`` swings (any foot), frame by frame and causally.

    A whole take knows when its feet land (:attr:`MotionReference.time_to_plant`); a stream does
    not, and without it the balance controller lands every swing foot ``default_s`` ahead and
    takes no early touchdown as a landing. On four generated walks of 20 s tracked as whole
    Motions, dropping the landing times took the falls from 1 to 14, and this prediction from
    the frames so far brought them back to 2. Fed live with no lookahead, the 22 recorded walks of
    benchmarks/results/tracking_table.txt fell 11 times with it and 14 without (14 and 11 of
    them without a fall); the 26 generated walks of bench_balance.py --generated, whose swings
    are less regular, 342 and 312 times (2 and 1 without a fall). Until a swing has been seen
    whole (the start, a jump) it predicts ``default_s``; a foot overdue predicts 0.
    """

    def __init__(self, n_feet: int, fps: float, default_s: float, memory: int = 4):
        self.fps, self.default_s = float(fps), float(default_s)
        self.swings: deque = deque(maxlen=int(memory))   # frames each recent swing lasted
        self._lift = np.zeros(n_feet, dtype=int)      # the frame each foot lifted off
        self._swinging = np.zeros(n_feet, dtype=bool)
        self._whole = np.zeros(n_feet, dtype=bool)    # its lift-off was seen
        self._frame = 0

    def restart(self) -> None:
        """The stream jumped: swings in progress have no known start (their length is not
        learnt); the lengths learnt so far are kept."""
        self._whole[:] = False

    def update(self, planted: np.ndarray) -> np.ndarray:
        """(F,) seconds to each foot's landing at the next frame, whose feet are ``planted``
        (F,) bool (0 for a planted foot)."""
        planted = np.asarray(planted, dtype=bool)
        out = np.zeros(len(planted))
        for f, down in enumerate(planted):
            if down:
                if self._swinging[f] and self._whole[f]:
                    self.swings.append(self._frame - self._lift[f])
                self._swinging[f] = False
                self._whole[f] = True
                continue
            if not self._swinging[f]:
                self._swinging[f], self._lift[f] = True, self._frame
            if self.swings:
                left = float(np.median(self.swings)) - (self._frame - self._lift[f])
                out[f] = max(left, 0.0) / self.fps
            else:
                out[f] = self.default_s
        self._frame += 1
        return out


class StreamReference:
    """Reference states from a live pose stream.

    The tracker hands each frame's start and end qpos, and the frames after it that it has
    taken already (``push``'s ``ahead``, BalanceConfig.stream_lookahead); the last ``window``
    frames are kept and a :class:`MotionReference` over them and those ahead answers queries
    within the present frame (derivatives there are one-sided at its end when nothing is
    ahead). When feet will land is seen in the frames ahead, or else predicted from the
    stream's earlier swings (:class:`LandingPredictor`; ``default_landing_s`` before any). With
    ``repair.plant_feet`` its frames are planted one by one as the figure reaches them
    (:class:`physics.planting.StreamPlanting`); the foot lock, the centre-of-mass re-planning and
    the pose smoothing, which need more of the future, are off.
    """

    def __init__(self, model: mujoco.MjModel, fps: float, feet: list[int],
                 repair: RepairConfig | None = None, window: int = 6,
                 default_landing_s: float = 0.25):
        # The foot lock needs a stance's landing frame, which a short window may not hold; the
        # centre-of-mass re-planning needs the accelerations ahead of the newest frame (run over
        # the window every frame it took the generated walks' live falls from 207 to 196 at
        # twice the cost), and the pose smoothing the frames after each one. The planting is
        # done causally (physics/planting.py).
        repair = repair or RepairConfig()
        if repair.foot_lock:
            log.info("foot_lock is not applied to a live stream (no landing frame to lock to)")
        if repair.foot_lock or repair.com_shift or repair.pose_smoothing_s:
            repair = dataclasses.replace(repair, foot_lock=False, com_shift=False,
                                         pose_smoothing_s=0.0)
        self.model, self.fps, self.feet, self.repair = model, float(fps), feet, repair
        # Each window's reference is built unplanted, then planted frame by frame.
        self._window_repair = dataclasses.replace(repair, plant_feet=False)
        self._planting = StreamPlanting(repair) if repair.plant_feet else None
        self._raw: MotionReference | None = None
        self._planted_poses: dict = {}
        self.window = int(window)
        self._frames: list[np.ndarray] = []
        self._t0 = 0.0
        self._ref: MotionReference | None = None
        # Each frame's own kinematics, computed once: consecutive windows share all but one
        # frame (without it the window's kinematics were most of the stream's reference cost).
        self._poses: dict = {}
        self.landing = LandingPredictor(len(feet), fps, default_landing_s)
        self._to_plant: list[np.ndarray] = []       # per frame of the window, as predicted

    def push(self, time_s: float, q_from: np.ndarray, q_to: np.ndarray,
             ahead: list[np.ndarray] | tuple = ()) -> None:
        """The frame starting at ``time_s`` goes from ``q_from`` to ``q_to``; ``ahead``: the
        stream's frames after ``q_to`` where the caller has them already (see
        ``BalanceConfig.stream_lookahead``): the window then differentiates across ``q_to``
        and sees the landings within them."""
        # np.allclose's test (rtol 1e-5, atol 1e-8) written out: the call cost a tenth of a push.
        jump = not self._frames or not bool(np.all(
            np.abs(self._frames[-1] - q_from) <= 1e-8 + 1e-5 * np.abs(q_from)))
        if jump:
            self._frames = [q_from.copy()]          # first frame, or a jump (a reset)
            self.landing.restart()
        self._frames.append(q_to.copy())
        self._frames = self._frames[-self.window:]
        self._t0 = time_s - (len(self._frames) - 2) / self.fps
        ahead = [np.asarray(q, dtype=float) for q in ahead]
        frames = np.array(self._frames + ahead)
        now = len(self._frames) - 1
        self._raw = ref = MotionReference(self.model, frames, self.fps, self.feet,
                                          self._window_repair, pose_cache=self._poses,
                                          like=self._raw)
        keys = [q.tobytes() for q in frames]
        if self._planting is not None:
            planted = self._planting.plant(ref, keys, now)
            ref = MotionReference(self.model, planted, self.fps, self.feet, self._window_repair,
                                  pose_cache=self._planted_poses, like=ref, lift=False)
            keep_only(self._planted_poses, [q.tobytes() for q in planted])
        self._ref = ref
        # Each frame's landing times as predicted when it was the newest, so that they do not
        # change under the controller (a frame's planting is judged once, causally); a landing
        # within the frames ahead is known, not predicted.
        if jump:
            self._to_plant = [self.landing.update(ref._planted[0])]
        predicted = self.landing.update(ref._planted[now])
        if ahead:
            horizon = len(ahead) / self.fps
            seen = ref.time_to_plant[now]
            predicted = np.where(seen < horizon - 1e-9, seen, np.maximum(predicted, horizon))
        self._to_plant.append(predicted)
        self._to_plant = self._to_plant[-len(self._frames):]
        ref.set_time_to_plant(np.concatenate([np.array(self._to_plant),
                                              ref.time_to_plant[now + 1:]]))
        keep_only(self._poses, keys)

    def at(self, time_s: float) -> ReferenceState:
        if self._ref is None:
            raise RuntimeError("StreamReference.at before any frame was pushed")
        return self._ref.at(time_s - self._t0)
