"""Physics tracking: a MuJoCo humanoid follows a kinematic pose stream, one control step per frame.

A :class:`Tracker` advances the simulation in lockstep with a reference (a Motion, wrapped in
:class:`MotionReference`, or anything with ``.step() -> Pose`` such as a live generator wrapped
in :class:`GeneratorReference`): each :meth:`Tracker.step` takes the next reference frame, runs
``substeps`` physics steps toward it (30 fps control, 300 Hz physics by default) and returns the
simulated pose as a walknet :class:`~walknet.bvh.Pose` on the reference's skeleton (local
rotations, root world pose, metres, Y up), so BVH export and :mod:`physics.metrics` treat it like
any motion.

Modes. ``TrackerConfig.mode`` names a controller factory in :data:`CONTROLLERS`; the controller
maps (model, data, target qpos, target qvel) to actuation before every physics substep (see
:class:`Controller`). Every report says which mode ran.

* ``"pd"``: each hinge's built-in position servo (gains from segment inertia, see
  :mod:`physics.mjcf`) pulls toward the reference angle, interpolated across the frame; the
  reference's joint velocity enters as ``kv * qdot_ref``; with ``feedforward`` the hinge torques
  of inverse dynamics of the reference (``mj_inverse``, contacts off) are added. The free root is
  not actuated, so the figure must balance on its joints alone: PD tracking without a balance
  controller falls within about a second, as expected.
* ``"assist"``: the same plus a residual wrench on the root (residual force control): a PD on root
  position and orientation toward the reference. It acts through the model's six root velocity
  servos (``assist_*``, off in other modes) rather than ``xfrc_applied``: at the gains that track
  (4 Hz on the whole body's mass and inertia) an explicit wrench on the light pelvis diverged
  within 0.2 s in every run, while the servos' damping is integrated implicitly. The height uses
  a softer PD (1 Hz) so the body stands on its legs rather than hanging from the assist. Its
  size is recorded every substep and reported as ``assist_share`` = mean |force| / (m g).
* ``"balance"``: the QP balance controller of :mod:`physics.balance` (another module's).

Swing clearance. In the "pd" and "assist" modes each target pose is repaired before it is
tracked: a swing foot moving fast and closer to the floor than ``swing_clearance`` is raised to
it by inverse kinematics on its leg (:class:`physics.repair.SwingClearance`). Recorded swing toes
skim the floor by a centimetre or two and the humanoid's toe boxes are larger than real toes, so
without it the swing toe strikes the floor once a stride. The balance mode lifts its swing feet
in its own QP. :attr:`TrackResult.swing_lift` says how much each frame was lifted; the metrics
compare with the reference as given.

A further mode is one :func:`register_controller` call with a factory ``f(tracker) ->
Controller``; a torque-level controller turns the servos off with
:meth:`Tracker.set_servo_gains` (0.0) and writes ``data.qfrc_applied``.

Falls. After every frame: the mean distance of the simulated joints from the reference's (over
``fall_distance``, 0.5 m), the root height (under ``fall_height`` of its standing height) and the
numerics (non-finite qpos/qvel/qacc, MuJoCo's bad-state warnings, runaway speeds) are checked.
Any of them is a fall: counted, its time and reason recorded in :attr:`Tracker.fall_times` and
:attr:`Tracker.fall_reasons`, a line logged, and the figure put back onto the reference pose and
velocity; tracking goes on. A deviation fall whose joints come within half of ``fall_distance``
once the reference is moved to the figure's floor position, its root within ``DRIFT_SAG_M`` of
the reference's height, is named ``"path drift"`` (the figure is upright, off the reference's
path) rather than ``"pose"``; both count as falls. Where the reference itself jumped (a
generator's re-seed) the reset starts at rest rather than at the jump's velocity.

Floor placement. The reference is lifted or lowered once, by :attr:`Tracker.height_offset`
metres, so its feet stand on the floor (see :meth:`Tracker._placement`); the simulated poses are
in the floor's frame (library y = 0). :attr:`TrackResult.placed` is the reference as tracked.

Stance anchoring and following (the balance mode's defaults). The reference is moved, frame by
frame, so that its standing foot neither slides nor hovers (:mod:`physics.anchor`,
``TrackerConfig.anchor_stance``; :attr:`TrackResult.anchor`), and the balance controller moves
it on to where the simulated standing feet are (``BalanceConfig.follow_stance``;
:attr:`TrackResult.follow`, the walker's path error): falls and the MPJPE are judged against
the reference so moved, and both offsets are reported beside them.
"""
from __future__ import annotations

import copy
import itertools
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable, Protocol

import mujoco
import numpy as np

from physics.anchor import AnchorConfig, StanceAnchor
from physics.frames import (motion_to_qpos, pose_to_qpos, qpos_to_motion, qpos_to_pose,
                           vec_from_mj)
from physics.mjcf import ASSIST_DOFS, Humanoid, HumanoidConfig, build_humanoid, load_humanoid
from physics.records import Recent
from physics.repair import RepairConfig, SwingClearance, smooth_pose
from walknet.bvh import Motion, Pose, Skeleton

log = logging.getLogger(__name__)

PLACEMENT_S = 2.0  # seconds of a Motion whose planted feet set its floor placement
DRIFT_SAG_M = 0.1  # a "path drift" fall keeps the root within this of the reference's height
# A reference velocity beyond these is a jump, not a motion (recorded Bandai walks and runs reach
# 4.3 m/s at the root and 16 rad/s in a hinge); a reset after a jump starts at rest.
JUMP_LINEAR_M_S = 10.0
JUMP_ANGULAR_RAD_S = 50.0
_BAD_STATE = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
              mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL)
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


class EndOfReference(Exception):
    """A finite reference (a Motion) has no more frames."""


@dataclass
class TrackerConfig:
    """Settings of a :class:`Tracker`.

    mode:          controller name in :data:`CONTROLLERS` ("pd", "assist", "balance", ...).
    fps:           control rate; a Motion is resampled to it (30, WalkNet's rate).
    substeps:      physics steps per frame; None: round(1 / (fps * the model's timestep)).
    gain_scale:    multiplies every servo's kp (kv by its square root: same damping ratio).
    feedforward:   add the inverse-dynamics hinge torques of the reference.
    contact_feedforward: in them, let the feet planted in the reference carry the root's share
                   (weight and push) instead of nobody. Measured worse (more foot sliding), off.
    stance_height: a sole within this of the floor, metres, counts as planted (contact_feedforward).
    assist_hz:     natural frequency of the assist's root PD, horizontal and rotation, Hz. On
                   the 22 recorded Bandai walks of the tracking table, with the swing-clearance
                   repair, 4 Hz gives MPJPE median 1.1 cm (worst 1.5) for a median assist of
                   0.36 m g, 3 Hz 1.3 (1.7) for 0.33, 2 Hz 1.7 (2.4) for 0.30, none falling.
                   (Before the repair 4 Hz gave a worst of 4.4 cm for 0.57 m g and 3 Hz left 4
                   walks over 5 cm.)
    assist_vertical_hz: the same for the root's height. 1: softer lets the legs carry more of
                   the weight on recorded walks (22 Bandai walks at 0.25 Hz: median assist 0.43
                   instead of 0.57 m g, worst MPJPE 4.5 cm) but lets generated walks sag and fall
                   (21 generated conditions: 72 falls instead of 19; 45 at 0.5 Hz).
    assist_damping: the assist's damping ratio.
    fall_distance: mean joint deviation from the reference, metres, that counts as a fall.
    fall_height:   root below this fraction of its standing height counts as a fall.
    max_speed:     any joint speed above this (rad/s or m/s) counts as a numerical blow-up.
    place_on_floor: lift/lower the reference so its feet stand on the floor.
    balance, repair: the "balance" mode's BalanceConfig and RepairConfig (None: defaults); the
                   repair's thresholds also shape the swing-clearance repair of pd and assist.
    anchor_stance: move the reference, frame by frame, so that the foot it stands on neither
                   slides nor hovers (:mod:`physics.anchor`); the offsets are reported as
                   ``TrackResult.anchor`` and the metrics compare with the reference so moved.
                   None (default): on in the "balance" mode, off in "pd" and "assist" (the
                   baselines follow the input as given). Decided when the tracker is built.
                   Why (measured before following the stance): on the 26 generated walks of
                   ``bench_balance.py --generated`` (20 s) the balance mode fell 269 times
                   instead of 324 (2 walks without a fall instead of 1), and on the 22 recorded
                   walks from three start frames each (``bench_balance_settings.py``) 47 of 66
                   runs went without a fall instead of 40, 26 falls instead of 36, pushes 70 of
                   132 survived instead of 69. Floor-plane anchoring alone: 46 of 66 and 315
                   falls; putting the foot down without AnchorConfig's 1 cm dead band: 42 of 66
                   and 294 falls.
    anchor:        the anchoring's :class:`~physics.anchor.AnchorConfig` (None: defaults).
    history_frames: how many frames of per-frame records (the anchoring's and the controller's
                   offsets, assist forces, swing lifts) and of falls the tracker keeps. None
                   (default): all of them, as :meth:`Tracker.run`'s TrackResult needs; a number:
                   at least the newest that many (fewer than twice as many: old ones go in
                   chunks), for a live session left running for hours (the viewer keeps 300;
                   :mod:`physics.records`). run() refuses a bounded tracker.
    swing_clearance: in the "pd" and "assist" modes, a target pose's swing foot moving faster
                   than RepairConfig.clear_speed keeps at least this many metres under its lowest
                   point (:class:`physics.repair.SwingClearance`: the leg lifts it by inverse
                   kinematics); 0 turns the repair off. The balance mode lifts swing feet in its
                   own QP. 0.032, the balance repair's clearance: under assist, the 21 generated
                   walks of ``walknet report`` (20 s each) went from a median MPJPE of 3.9 to
                   1.8 cm (19 instead of 14 under 5 cm) and a median assist of 0.73 to 0.47 m g;
                   the 22 recorded walks of ``benchmarks/results/tracking_table.txt`` from 2.3 to
                   1.1 cm and 0.57 to 0.36 m g. Lifting by speed as well (the balance repair's
                   lift_gain) measured no better on the generated walks.
    """

    mode: str = "pd"
    fps: float = 30.0
    substeps: int | None = None
    gain_scale: float = 1.0
    feedforward: bool = True
    contact_feedforward: bool = False
    stance_height: float = 0.02
    assist_hz: float = 4.0
    assist_vertical_hz: float = 1.0
    assist_damping: float = 1.0
    fall_distance: float = 0.5
    fall_height: float = 0.5
    max_speed: float = 200.0
    place_on_floor: bool = True
    swing_clearance: float = 0.032
    balance: "BalanceConfig | None" = None
    repair: "RepairConfig | None" = None
    anchor_stance: bool | None = None
    anchor: AnchorConfig | None = None
    history_frames: int | None = None

    def validated(self) -> "TrackerConfig":
        if self.mode not in CONTROLLERS:
            raise ValueError(f"unknown tracking mode {self.mode!r}; known: {sorted(CONTROLLERS)}")
        for name in ("fps", "assist_hz", "assist_vertical_hz", "fall_distance", "fall_height",
                     "max_speed", "stance_height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"TrackerConfig.{name} must be a positive number, got {v!r}")
        for name in ("gain_scale", "assist_damping", "swing_clearance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"TrackerConfig.{name} must be >= 0, got {v!r}")
        if self.balance is not None or self.repair is not None:
            from physics.balance import BalanceConfig

            for name, cls in (("balance", BalanceConfig), ("repair", RepairConfig)):
                v = getattr(self, name)
                if v is not None and not isinstance(v, cls):
                    raise ValueError(f"TrackerConfig.{name} must be a {cls.__name__} or None, "
                                     f"got {type(v).__name__}")
        if self.anchor_stance not in (None, True, False):
            raise ValueError("TrackerConfig.anchor_stance must be None, True or False, got "
                             f"{self.anchor_stance!r}")
        if self.anchor is not None and not isinstance(self.anchor, AnchorConfig):
            raise ValueError("TrackerConfig.anchor must be an AnchorConfig or None, got "
                             f"{type(self.anchor).__name__}")
        h = self.history_frames
        if h is not None and (isinstance(h, bool) or not isinstance(h, int) or h < 1):
            raise ValueError("TrackerConfig.history_frames must be a positive integer or None, "
                             f"got {h!r}")
        if self.substeps is not None and (int(self.substeps) != self.substeps or self.substeps < 1):
            raise ValueError("TrackerConfig.substeps must be a positive integer, "
                             f"got {self.substeps}")
        return self


# --------------------------------------------------------------------------------------------
# References


class MotionReference:
    """A Motion as a pose stream at ``fps``: :meth:`step` gives frame 0, 1, ... then raises
    :class:`EndOfReference`."""

    def __init__(self, motion: Motion, fps: float = 30.0):
        if motion.num_frames < 2:
            raise ValueError(f"a reference motion needs at least 2 frames, got {motion.num_frames}")
        if not (np.all(np.isfinite(motion.rotations)) and np.all(np.isfinite(motion.translations))):
            raise ValueError("the reference motion has NaN or infinite values")
        self.motion = motion.resample(fps)
        self.fps = float(fps)
        self.skeleton = motion.skeleton
        self._t = 0

    def __len__(self) -> int:
        return self.motion.num_frames

    def step(self) -> Pose:
        if self._t >= self.motion.num_frames:
            raise EndOfReference(f"{self.motion.source or 'the motion'} has "
                                 f"{self.motion.num_frames} frames")
        pose = self.motion.frame(self._t)
        self._t += 1
        return pose


class GeneratorReference:
    """A live generator (``.step(descriptor, clamp) -> Pose``) as a pose stream; assign
    :attr:`descriptor` at any time to steer it.

    The generator runs open loop: its history window holds its own frames, not the simulated
    ones. Closing the loop (the simulated frame, encoded as the checkpoint's features, written
    over the generator's in its window each frame) measured worse in balance mode: over the
    nine affect zones, 10 s each with no lookahead, 19 falls open loop, 36 with the joint
    rotations fed back half-way (their foot sliding rising from 27-111 to 58-120 cm/s) and 71
    fed back whole: conditioned on a body that lags its reference, the model makes a worse
    walk rather than one the body can follow."""

    def __init__(self, generator, descriptor, clamp: bool = False):
        self.generator = generator
        self.descriptor = descriptor
        self.clamp = clamp
        self.skeleton = generator.skeleton
        self.fps = float(generator.fps)

    def step(self) -> Pose:
        return self.generator.step(self.descriptor, clamp=self.clamp)


def as_reference(reference, fps: float = 30.0):
    """A pose stream from a Motion or from an object with ``.step() -> Pose``."""
    if isinstance(reference, Motion):
        return MotionReference(reference, fps)
    if callable(getattr(reference, "step", None)):
        return reference
    raise TypeError("a reference is a Motion or has .step() -> Pose, "
                    f"got {type(reference).__name__}")


# --------------------------------------------------------------------------------------------
# Controllers


class Controller(Protocol):
    """What a tracking mode provides.

    ``frame(q_from, q_to, v_ref)`` runs once per control frame with the reference qpos at the
    frame's start and end and the reference qvel over it (for work that holds for a frame, such
    as feedforward); ``__call__(model, data, q_target, v_target)`` runs before every physics
    substep, between ``mj_step1`` and ``mj_step2`` (so ``data``'s kinematics, inertia, contacts
    and bias forces describe its current state), with the target interpolated to the substep's
    end, and writes ``data.ctrl``,
    ``data.qfrc_applied`` or ``data.xfrc_applied``; ``reset()`` clears state after a fall. An
    optional ``record(data)`` runs after every substep, and an optional
    ``start_state(time_s, qpos, qvel) -> (qpos, qvel)`` chooses the state the simulation starts
    in and is reset onto after a fall (a mode that follows a repaired reference starts on it).
    """

    name: str

    def reset(self) -> None: ...

    def frame(self, q_from: np.ndarray, q_to: np.ndarray, v_ref: np.ndarray) -> None: ...

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData, q_target: np.ndarray,
                 v_target: np.ndarray) -> None: ...


class PDController:
    """Servo targets, the reference velocity through the servos' damping, and (optionally) the
    inverse-dynamics feedforward of the reference."""

    name = "pd"

    def __init__(self, tracker: "Tracker"):
        self.tracker = tracker
        m = tracker.model
        self.servos = tracker.servos
        self.kv = -m.actuator_biasprm[self.servos, 2].copy()  # position servo: -kp q - kv qdot
        self.feedforward = tracker.config.feedforward
        # Inverse dynamics of the reference without contacts or limits: the torques that move
        # the segments along it; the root's six rows are what balance (or the assist) must add.
        self._inv_model = copy.copy(m)
        self._inv_model.opt.disableflags |= (mujoco.mjtDisableBit.mjDSBL_CONTACT
                                             | mujoco.mjtDisableBit.mjDSBL_LIMIT)
        self._inv_data = mujoco.MjData(self._inv_model)
        self._prev_v = None
        self.tau_ff = np.zeros(m.nv - 6)

    def reset(self) -> None:
        self._prev_v = None

    def frame(self, q_from, q_to, v_ref) -> None:
        if not self.feedforward:
            return
        if self._prev_v is None:
            self._prev_v = v_ref
        m, d = self._inv_model, self._inv_data
        d.qpos[:] = q_to
        d.qvel[:] = v_ref
        d.qacc[:] = (v_ref - self._prev_v) * self.tracker.config.fps
        mujoco.mj_inverse(m, d)
        tau = d.qfrc_inverse.copy()
        if self.tracker.config.contact_feedforward:
            tau = self._through_stance_feet(tau)
        self.tau_ff = tau[6:]
        self._prev_v = v_ref

    def _through_stance_feet(self, tau: np.ndarray) -> np.ndarray:
        """Hand the root's share of the inverse-dynamics forces to the planted feet.

        tau (nv,): generalised forces that move the reference as it moves; its first six rows are
        the wrench the root would need from outside. Find foot wrenches f (least norm) with
        J_root^T f = tau_root and take J_joints^T f off the joint torques, which then push on the
        floor as the reference does.
        """
        m, d = self._inv_model, self._inv_data
        jacs = []
        for body, point in self.tracker.stance_points(d):
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jp, jr, point, body)
            jacs.append(np.vstack([jp, jr]))
        if not jacs:
            return tau
        J = np.vstack(jacs)  # (6 feet, nv)
        f = np.linalg.lstsq(J[:, :6].T, tau[:6], rcond=None)[0]
        return tau - J.T @ f

    def __call__(self, model, data, q_target, v_target) -> None:
        data.ctrl[self.servos] = q_target[7:]
        data.qfrc_applied[6:] = self.kv * v_target[6:]
        if self.feedforward:
            data.qfrc_applied[6:] += self.tau_ff


class AssistController(PDController):
    """PD plus the residual root wrench of the assist mode (see the module docstring).

    A velocity servo with gain kd and target v_ref + (kp / kd) e exerts kd (v_ref - v) + kp e,
    a PD on the root error e, with its damping integrated implicitly by MuJoCo.
    """

    name = "assist"

    def __init__(self, tracker: "Tracker"):
        super().__init__(tracker)
        m, cfg = tracker.model, tracker.config
        self.assist = tracker.assist_actuators
        w = 2 * np.pi * np.array([cfg.assist_hz, cfg.assist_hz, cfg.assist_vertical_hz,
                                  cfg.assist_hz, cfg.assist_hz, cfg.assist_hz])
        mass = float(m.body_subtreemass[tracker.root_body])
        # The whole body's rotational inertia about the root, standing: the free joint's
        # rotational diagonal of the joint-space inertia matrix.
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        inertia = np.concatenate([np.full(3, mass), np.diag(M)[3:6]])
        kd = 2 * cfg.assist_damping * inertia * w
        self.kp_over_kd = inertia * w * w / np.maximum(kd, 1e-9)
        m.actuator_gainprm[self.assist, 0] = kd
        m.actuator_biasprm[self.assist, 2] = -kd
        self._err = np.zeros(6)
        self._rot = np.zeros(3)

    def __call__(self, model, data, q_target, v_target) -> None:
        super().__call__(model, data, q_target, v_target)
        self._err[:3] = q_target[:3] - data.qpos[:3]
        # Orientation error in the root's own frame, the frame of the free joint's angular dofs.
        mujoco.mju_subQuat(self._rot, q_target[3:7], data.qpos[3:7])
        self._err[3:] = self._rot
        data.ctrl[self.assist] = v_target[:6] + self.kp_over_kd * self._err

    def record(self, data) -> None:
        f = data.actuator_force[self.assist]
        tr = self.tracker
        tr._assist_sum[0] += math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        tr._assist_sum[1] += math.sqrt(f[3] * f[3] + f[4] * f[4] + f[5] * f[5])
        tr._assist_n += 1


def _balance_controller(tracker: "Tracker") -> Controller:
    from physics.balance import BalanceTracking  # the QP balance mode (physics/balance.py)

    return BalanceTracking(tracker)


CONTROLLERS: dict[str, Callable[["Tracker"], Controller]] = {
    "pd": PDController,
    "assist": AssistController,
    "balance": _balance_controller,
}


def register_controller(name: str, factory: Callable[["Tracker"], Controller]) -> None:
    """Make ``TrackerConfig(mode=name)`` use ``factory(tracker)``."""
    CONTROLLERS[name] = factory


# --------------------------------------------------------------------------------------------
# Tracker


@dataclass
class TrackResult:
    """A finished tracking run, the reference and the simulation frame for frame.

    kinematic: the reference as given, at the control rate; placed: as tracked (after floor
    placement and stance anchoring); physics: the simulated poses (floor at y = 0).
    assist_force / assist_torque: (T-1,) mean |assist force| (N) and |torque| (N m) per frame,
    zeros outside assist mode. anchor: (T, 3) the stance anchoring's offsets of the root, metres
    in the library's world (Y up; zeros when it is off): placed = kinematic + floor placement +
    anchor, so ``anchor`` is how far the reference as given was from what its feet can reach.
    follow: (T, 3) likewise, how far the controller moved its reference to where the simulated
    walker stands (the balance mode's BalanceConfig.follow_stance; zeros for pd and assist):
    placed includes it too, so it is the walker's path error.
    """

    kinematic: Motion
    physics: Motion
    placed: Motion
    mode: str
    falls: int
    fall_times: list[float]
    fall_reasons: list[str]
    duration_s: float
    wall_s: float
    height_offset: float
    assist_force: np.ndarray
    assist_torque: np.ndarray
    feedforward: bool
    substeps: int
    timestep: float
    swing_lift: np.ndarray
    anchor: np.ndarray | None = None
    follow: np.ndarray | None = None

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per second of the tracker's own wall time."""
        return self.duration_s / max(self.wall_s, 1e-9)


class Tracker:
    """Simulate a humanoid following a reference pose stream (see the module docstring).

    model_or_skeleton: a :class:`~physics.mjcf.Humanoid`, a MjModel, an MJCF path or XML string
        built by :func:`~physics.mjcf.build_humanoid`, or a Skeleton (a humanoid is then built for
        it, shaped by ``build_reference`` or by the reference itself when it is a Motion).
    reference: a Motion or an object with ``.step() -> Pose`` on the model's skeleton.
    config: :class:`TrackerConfig`; humanoid_config: how to build a model for a Skeleton.

    State: :attr:`model`, :attr:`data` (MuJoCo, a copy of the humanoid's model whose servo gains
    this tracker sets), :attr:`falls`, :attr:`fall_times`, :attr:`frame`, :attr:`time`,
    :attr:`height_offset`, :attr:`assist_forces` (mean |force| per frame, N).
    """

    def __init__(self, model_or_skeleton, reference, config: TrackerConfig | None = None,
                 humanoid_config: HumanoidConfig | None = None,
                 build_reference: Motion | None = None):
        self.config = (config or TrackerConfig()).validated()
        if isinstance(model_or_skeleton, Skeleton):
            shape = build_reference if build_reference is not None else (
                reference if isinstance(reference, Motion) else None)
            model_or_skeleton = build_humanoid(model_or_skeleton, humanoid_config, shape)
        self.humanoid: Humanoid = load_humanoid(model_or_skeleton)
        self.layout = self.humanoid.layout
        self.model = copy.copy(self.humanoid.model)
        self.data = mujoco.MjData(self.model)
        self.reference = as_reference(reference, self.config.fps)
        ref_sk = getattr(self.reference, "skeleton", None)
        if ref_sk is not None and ref_sk.names != self.layout.skeleton.names:
            raise ValueError("the reference's skeleton has other joints than the humanoid's "
                             f"({len(ref_sk.names)} vs {len(self.layout.skeleton.names)}); build "
                             "the model from the reference's skeleton")
        ref_fps = getattr(self.reference, "fps", self.config.fps)
        if abs(ref_fps - self.config.fps) > 1e-3 * self.config.fps:
            raise ValueError(f"the reference streams at {ref_fps} fps, the tracker runs at "
                             f"{self.config.fps}; a Motion is resampled, a live stream must match")
        self.root_body = self.model.body(self.layout.root).id
        self.servos = slice(0, self.model.nv - 6)
        ids = [self.model.actuator(f"assist_{a}").id for a in ASSIST_DOFS]
        self.assist_actuators = slice(ids[0], ids[-1] + 1)
        self.substeps = int(self.config.substeps or max(
            1, round(1.0 / (self.config.fps * self.model.opt.timestep))))
        self.model.opt.timestep = 1.0 / (self.config.fps * self.substeps)
        self._kp0 = self.model.actuator_gainprm[self.servos, 0].copy()
        self._kv0 = -self.model.actuator_biasprm[self.servos, 2].copy()
        self.set_servo_gains(self.config.gain_scale)
        self._ref_data = mujoco.MjData(self.model)
        self._sole_ids = np.array([self.model.geom(g).id for g in self.layout.sole_geoms])
        sides: dict = {}
        for g in self._sole_ids:
            body = self.layout.body(self.model.body(int(self.model.geom_bodyid[g])).name)
            sides.setdefault(body.side, []).append(int(g))
        self._foot_groups = list(sides.values())
        self._site_ids = self.humanoid.site_ids[self.humanoid.site_ids >= 0]
        # The topmost joint of the skeleton the body hangs from (a carrier, else the body root):
        # floor placement and anchoring move it.
        self._top = self.skeleton.index(self.layout.carriers[0] if self.layout.carriers
                                        else self.layout.root)
        self.mode = self.config.mode
        self.controller: Controller = CONTROLLERS[self.mode](self)

        keep = self.config.history_frames
        self.falls = 0
        self.fall_times = Recent(keep=keep)
        self.fall_reasons = Recent(keep=keep)   # "path drift", "pose", "low root", "numerics"
        self.frame = 0
        self.time = 0.0
        self.wall_s = 0.0
        self.repair_s = 0.0     # of wall_s, the repairs of a whole reference
        self.assist_forces = Recent(keep=keep)
        self.assist_torques = Recent(keep=keep)
        self.swing_lifts = Recent(keep=keep)
        self._clearance_repair: SwingClearance | None = None
        self._clearance = self._swing_clearance()
        self._assist_sum = np.zeros(2)
        self._assist_n = 0
        self._warnings = 0

        self._consumed = 0    # reference frames taken so far
        # Frames taken ahead of the one simulated (peek), with their qpos, in order.
        self._ahead: deque = deque()
        # A Motion's frames as qpos, converted at once (see _target_qpos); placed below.
        self._targets = None
        # The whole Motion's rotations and translations as tracked: the balance mode's pose
        # smoothing applied (RepairConfig.pose_smoothing_s); None for a stream.
        self.tracked_pose: tuple[np.ndarray, np.ndarray] | None = None
        if isinstance(self.reference, MotionReference):
            mo = self.reference.motion
            t0 = time.perf_counter()
            self.tracked_pose = self._smoothed(mo.rotations, mo.translations)
            self.add_repair_time(time.perf_counter() - t0)
            self._targets = motion_to_qpos(self.layout, *self.tracked_pose, unwrap=False)
        first = self._next_pose()
        self.first_pose = first
        q0 = pose_to_qpos(self.layout, first) if self._targets is None else self._targets[0].copy()
        self.height_offset = self._placement(q0) if self.config.place_on_floor else 0.0
        q0[2] += self.height_offset
        if self._targets is not None:
            self._targets[:, 2] += self.height_offset
        anchoring = self.config.anchor_stance
        if anchoring is None:
            anchoring = self.mode == "balance"
        self._anchor = (StanceAnchor(self.model, self.layout.sole_geoms, self.config.anchor)
                        if anchoring else None)
        # Per reference frame, the anchoring's offsets: a whole Motion's at once (an array),
        # a live stream's as its frames come (a Recent: the newest history_frames).
        self._anchor_offsets: np.ndarray | Recent = Recent(keep=keep)
        self._follows = Recent([np.zeros(3)], keep=keep)  # the controller's, frame by frame
        if self._anchor is not None:
            if self._targets is not None:
                t0 = time.perf_counter()
                self._targets, self._anchor_offsets = self._anchor.anchor_all(self._targets,
                                                                              self.config.fps)
                self.add_repair_time(time.perf_counter() - t0)
                q0 = self._targets[0].copy()
            else:
                q0 = self._anchor(q0, self.config.fps)
                self._anchor_offsets.append(self._anchor.offset.copy())
        self._q_ref, self._template = q0, first
        # The first frame's velocity needs the second frame: taken ahead, for the first step.
        v0 = np.zeros(self.model.nv)
        second = self.peek(1)
        if second:
            v0 = self._velocity(q0, second[0])
        self._reset_to(*self._start_state(0.0, q0, v0))

    def _smoothed(self, rotations: np.ndarray, translations: np.ndarray):
        """A whole Motion's pose as the mode tracks it: smoothed over time in balance mode
        (physics.repair.smooth_pose), as given otherwise."""
        seconds = (self.config.repair or RepairConfig()).pose_smoothing_s
        if self.mode != "balance" or seconds <= 0:
            return rotations, translations
        return smooth_pose(rotations, translations, seconds * self.config.fps)

    # ---- public -----------------------------------------------------------------------------

    @property
    def skeleton(self) -> Skeleton:
        return self.layout.skeleton

    def set_mode(self, mode: str) -> None:
        """Switch between the "pd" and "assist" modes mid-run: the simulation goes on from its
        present state (no reset onto the reference); the assist's servos are turned off or on.
        Other modes keep state of their own, so changing to or from one needs a new Tracker."""
        switchable = ("pd", "assist")
        if mode == self.mode:
            return
        if mode not in switchable or self.mode not in switchable:
            raise ValueError(f"set_mode switches between {switchable}; from {self.mode!r} to "
                             f"{mode!r} needs a new Tracker")
        self.model.actuator_gainprm[self.assist_actuators, 0] = 0.0
        self.model.actuator_biasprm[self.assist_actuators, 2] = 0.0
        self.data.ctrl[self.assist_actuators] = 0.0
        self.config = replace(self.config, mode=mode)
        self.mode = mode
        self.controller = CONTROLLERS[mode](self)
        self._clearance = self._swing_clearance()

    def set_servo_gains(self, scale: float) -> None:
        """Scale every hinge servo's kp by ``scale`` and kv by its square root (0: off)."""
        kp = self._kp0 * scale
        kv = self._kv0 * math.sqrt(scale)
        self.model.actuator_gainprm[self.servos, 0] = kp
        self.model.actuator_biasprm[self.servos, 1] = -kp
        self.model.actuator_biasprm[self.servos, 2] = -kv
        if hasattr(getattr(self, "controller", None), "kv"):
            self.controller.kv = kv.copy()

    @property
    def target_pose(self) -> Pose:
        """The reference pose of the frame the figure is at, as the reference gave it (before
        the floor placement and the stance anchoring): with a lookahead it lags the reference's
        newest frame by that many frames (see :meth:`peek`)."""
        return self._template

    def current_pose(self) -> Pose:
        """The simulated pose now (library convention, floor at y = 0)."""
        template = self._template
        move = self._follows[-1] + (self._anchor_offset_at(self.frame) if self._anchor is not None
                                    else 0.0)
        if np.any(move):
            # Joints above the body root (Bandai's joint_Root) come from the template: moved
            # with the reference, they stay with the body instead of on the path as given.
            template = Pose(template.skeleton, template.rotations, template.translations.copy())
            template.translations[self._top] += vec_from_mj(move)
        return qpos_to_pose(self.layout, self.data.qpos, template)

    def step(self) -> Pose:
        """Advance one control frame toward the next reference pose; the simulated pose.

        Raises :class:`EndOfReference` when a finite reference is exhausted.
        """
        self._advance()
        return self.current_pose()

    def _advance(self) -> None:
        """:meth:`step` without building the simulated Pose (``run`` converts all at the end)."""
        ahead = self._ahead.popleft() if self._ahead else None
        target = ahead[0] if ahead is not None else self._next_pose()
        t0 = time.perf_counter()
        q_from = self._q_ref
        q_to = ahead[1] if ahead is not None else self._target_qpos(target, self._consumed - 1)
        lift = 0.0
        if self._clearance is not None:
            q_to, lifts = self._clearance(q_from, q_to, self.config.fps)
            lift = float(lifts.max(initial=0.0))
        self.swing_lifts.append(lift)
        v_ref = self._velocity(q_from, q_to)
        self.controller.frame(q_from, q_to, v_ref)
        self._assist_sum[:] = 0.0
        self._assist_n = 0
        m, d = self.model, self.data
        record = getattr(self.controller, "record", None)
        # Targets move across the frame instead of jumping at its start: linear in positions
        # and angles, normalised linear (the arc is short) in the root's orientation.
        a = (np.arange(1, self.substeps + 1) / self.substeps)[:, None]
        targets = q_from + a * (q_to - q_from)
        same = np.sign(np.dot(q_from[3:7], q_to[3:7])) or 1.0
        quat = (1 - a) * q_from[3:7] + a * same * q_to[3:7]
        targets[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        for q_t in targets:
            # mj_step split in two: the controller sees the kinematics, inertia, contacts and
            # bias forces of the state it acts on (a QP controller needs them; mj_step alone
            # leaves them describing the state before the step).
            mujoco.mj_step1(m, d)
            self.controller(m, d, q_t, v_ref)
            mujoco.mj_step2(m, d)
            if record is not None:
                record(d)
        n = max(self._assist_n, 1)
        self.assist_forces.append(float(self._assist_sum[0] / n))
        self.assist_torques.append(float(self._assist_sum[1] / n))
        self.frame += 1
        self.time = self.frame / self.config.fps
        self._q_ref, self._template = q_to, target
        # A controller that moves its reference with the walker (the balance mode following
        # its stance) is judged against the reference so moved.
        follow = getattr(self.controller, "follow", None)
        self._follows.append(np.zeros(3) if follow is None else follow.copy())
        if follow is not None:
            q_to = q_to.copy()
            q_to[:3] += follow
        failure = self._failure(q_to)
        if failure:
            kind, reason = failure
            self.falls += 1
            self.fall_times.append(self.time)
            self.fall_reasons.append(kind)
            log.info("fall %d at %.2f s (%s): reset onto the reference", self.falls, self.time,
                     reason)
            v = v_ref if self._continuous(v_ref) else np.zeros_like(v_ref)
            self._reset_to(*self._start_state(self.time, q_to, v))
            self.controller.reset()
        self.wall_s += time.perf_counter() - t0

    def run(self, max_frames: int | None = None, progress: bool = False) -> TrackResult:
        """Track until the reference ends or ``max_frames`` frames have been stepped."""
        from tqdm import tqdm

        if self.config.history_frames is not None:
            raise ValueError("run() returns every frame's records, and this tracker keeps only "
                             f"the newest {self.config.history_frames} "
                             "(TrackerConfig.history_frames): step() it instead")
        kin, sim = [self.first_pose], [self.data.qpos.copy()]
        total = max_frames
        if isinstance(self.reference, MotionReference):
            left = len(self.reference) - 1
            total = left if total is None else min(total, left)
        with tqdm(total=total, disable=not progress, desc=f"tracking ({self.mode})",
                  unit="frame") as bar:
            while max_frames is None or len(sim) <= max_frames:
                try:
                    self._advance()
                except EndOfReference:
                    break
                kin.append(self._template)
                sim.append(self.data.qpos.copy())
                bar.update(1)
        fps = self.config.fps
        kinematic = Motion.from_poses(kin, fps, "reference")
        placed = Motion(kinematic.skeleton, kinematic.rotations.copy(),
                        kinematic.translations.copy(), fps, "reference (placed)")
        placed.translations[:, self._top, 1] += self.height_offset
        anchor = vec_from_mj(self.anchor_offsets[:len(sim)])
        follow = vec_from_mj(self.follow_offsets[:len(sim)])
        placed.translations[:, self._top] += anchor + follow
        # The simulated poses in one conversion; the reference frames as tracked give what the
        # model does not simulate (the joints above the body root among them: taken as given,
        # they would stay on the unanchored path and count in the MPJPE).
        rotations, translations = qpos_to_motion(self.layout, np.array(sim),
                                                 placed.rotations, placed.translations)
        physics = Motion(kinematic.skeleton, rotations, translations, fps,
                         f"physics ({self.mode})")
        return TrackResult(
            kinematic=kinematic, physics=physics,
            placed=placed, mode=self.mode, falls=self.falls, fall_times=list(self.fall_times),
            fall_reasons=list(self.fall_reasons),
            duration_s=(len(sim) - 1) / fps, wall_s=self.wall_s, height_offset=self.height_offset,
            assist_force=np.array(self.assist_forces), assist_torque=np.array(self.assist_torques),
            feedforward=self.config.feedforward, substeps=self.substeps,
            timestep=float(self.model.opt.timestep), swing_lift=np.array(self.swing_lifts),
            anchor=anchor, follow=follow)

    def stance_points(self, d: mujoco.MjData) -> list[tuple[int, np.ndarray]]:
        """(body id, world point on the floor) for each foot whose sole is within
        ``stance_height`` of the floor in ``d`` (kinematics computed): the foot body while its
        own box is down (the toes when only they are), under the mean of the low corners."""
        out = []
        for geoms in self._foot_groups:  # a foot's box comes before its toes'
            body, low = None, []
            for g in geoms:
                c = self._corners(d, g)
                near = c[c[:, 2] < self.config.stance_height]
                if len(near):
                    low.append(near)
                    body = int(self.model.geom_bodyid[g]) if body is None else body
            if body is not None:
                point = np.concatenate(low).mean(axis=0)
                point[2] = 0.0
                out.append((body, point))
        return out

    # ---- internals --------------------------------------------------------------------------

    def _swing_clearance(self) -> SwingClearance | None:
        if self.mode not in ("pd", "assist") or self.config.swing_clearance <= 0:
            return None
        if self._clearance_repair is None:
            base = self.config.repair or RepairConfig()
            self._clearance_repair = SwingClearance(
                self.model, self.layout.sole_geoms,
                replace(base, lift_gain=0.0, min_clearance=self.config.swing_clearance))
        return self._clearance_repair

    def peek(self, n: int) -> list[np.ndarray]:
        """The qpos of up to ``n`` reference frames after the one being simulated, taken from
        the reference now (fewer where a finite one ends) and simulated in turn later: a
        controller looks ahead of a live stream with them, at the price of the stream running
        ``n`` frames ahead of the figure. Converted, placed and anchored as every frame is."""
        while len(self._ahead) < n:
            try:
                pose = self._next_pose()
            except EndOfReference:
                break
            self._ahead.append((pose, self._target_qpos(pose, self._consumed - 1)))
        return [q.copy() for _, q in itertools.islice(self._ahead, n)]

    def _next_pose(self) -> Pose:
        pose = self.reference.step()
        self._check_pose(pose)
        self._consumed += 1
        return pose

    def _target_qpos(self, pose: Pose, index: int) -> np.ndarray:
        """The qpos of reference frame ``index`` (``pose``), placed on the floor and anchored
        to its stance (a live stream's frames are asked for once each, in order)."""
        if self._targets is not None:
            return self._targets[index].copy()
        q = pose_to_qpos(self.layout, pose, self.height_offset)
        if self._anchor is None:
            return q
        q = self._anchor(q, self.config.fps)
        self._anchor_offsets.append(self._anchor.offset.copy())
        return q

    def add_repair_time(self, seconds: float) -> None:
        """Count ``seconds`` of repairing a whole reference (smoothing, anchoring, a controller's
        repaired reference) as tracking time: in :attr:`wall_s` and :attr:`repair_s`."""
        self.wall_s += seconds
        self.repair_s += seconds

    @property
    def follow_offsets(self) -> np.ndarray:
        """(T, 3) metres the controller moved the reference frame by frame so far (MuJoCo's
        world; zeros for a controller that does not follow the walker); with
        TrackerConfig.history_frames, only the newest (see there)."""
        return np.array(list(self._follows))

    @property
    def anchored(self) -> bool:
        """Whether this tracker anchors its reference to the stance (``anchor_stance``)."""
        return self._anchor is not None

    def _anchor_offset_at(self, index: int) -> np.ndarray:
        offsets = self._anchor_offsets
        if isinstance(offsets, Recent):      # a live stream's, as its frames came
            return offsets.at(min(index, offsets.total - 1))
        return offsets[min(index, len(offsets) - 1)]

    @property
    def anchor_offsets(self) -> np.ndarray:
        """(T, 3) metres the stance anchoring added to each reference frame's root so far
        (MuJoCo's world, z up; zeros when anchoring is off); a live stream's with
        TrackerConfig.history_frames: only the newest (see there)."""
        if self._anchor is None:
            n = len(self._targets) if self._targets is not None else self._consumed
            return np.zeros((n, 3))
        offsets = self._anchor_offsets
        return np.array(list(offsets)) if isinstance(offsets, Recent) else np.asarray(offsets)

    def _check_pose(self, pose: Pose) -> None:
        if not (np.all(np.isfinite(pose.rotations)) and np.all(np.isfinite(pose.translations))):
            raise ValueError(f"the reference gave a non-finite pose at frame {self.frame}")

    def _velocity(self, q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
        v = np.zeros(self.model.nv)
        mujoco.mj_differentiatePos(self.model, v, 1.0 / self.config.fps, q_from, q_to)
        return v

    def _corners(self, d: mujoco.MjData, g: int) -> np.ndarray:
        """(8, 3) world corners of box geom ``g``."""
        half = _CORNERS * self.model.geom_size[g]
        return d.geom_xpos[g] + half @ d.geom_xmat[g].reshape(3, 3).T

    def _lowest_sole(self, d: mujoco.MjData) -> float:
        return min(float(self._corners(d, g)[:, 2].min()) for g in self._sole_ids)

    def _placement(self, q0: np.ndarray) -> float:
        """Metres to add to the reference root's height so its feet stand on the floor.

        A Motion: minus the median, over its first PLACEMENT_S seconds, of each frame's lowest
        sole corner (in a walk some foot is planted in nearly every frame, while one frame alone
        may be a heel strike or toe-off whose box corner dips a centimetre below the real foot).
        A live stream: minus its first frame's lowest corner.
        """
        if self._targets is not None:
            qs = self._targets[:int(round(PLACEMENT_S * self.config.fps))]
        else:
            qs = q0[None]
        d = self._ref_data
        lows = []
        for q in qs:
            d.qpos[:] = q
            mujoco.mj_kinematics(self.model, d)
            lows.append(self._lowest_sole(d))
        return -float(np.median(lows))

    def _start_state(self, time_s: float, qpos: np.ndarray, qvel: np.ndarray):
        """The state to (re)start the simulation in at ``time_s``: the reference's pose, or the
        controller's own version of it where the controller follows a repaired reference (the
        balance mode's feet planted flat on the floor: started off it, a foot left a centimetre
        up or down lands with an impact)."""
        start = getattr(self.controller, "start_state", None)
        return (qpos, qvel) if start is None else start(time_s, qpos, qvel)

    def _reset_to(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        d = self.data
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        d.qacc_warmstart[:] = 0.0
        d.xfrc_applied[:] = 0.0
        d.qfrc_applied[:] = 0.0
        d.ctrl[:] = 0.0
        d.ctrl[self.servos] = qpos[7:]
        mujoco.mj_forward(self.model, d)
        self._warnings = self._bad_warnings()

    def _bad_warnings(self) -> int:
        """How many times MuJoCo found a non-finite or huge state (it then resets the data)."""
        return sum(int(self.data.warning[w].number) for w in _BAD_STATE)

    def _failure(self, q_ref: np.ndarray) -> tuple[str, str] | None:
        """(kind, why) when the simulation counts as fallen (or blown up) now, None if not."""
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
                and np.all(np.isfinite(d.qacc))):
            return "numerics", "non-finite state"
        if self._bad_warnings() != self._warnings:
            return "numerics", "MuJoCo reported an unstable simulation"
        speed = float(np.abs(d.qvel).max())
        if speed > self.config.max_speed:
            return "numerics", f"runaway speed {speed:.0f}"
        dev = self._deviation(q_ref)
        if dev > self.config.fall_distance:
            q = q_ref.copy()
            q[:2] = d.qpos[:2]
            rest = self._deviation(q)
            sag = float(q_ref[2] - d.qpos[2])
            upright = rest < 0.5 * self.config.fall_distance and abs(sag) < DRIFT_SAG_M
            return ("path drift" if upright else "pose"), (
                f"mean joint deviation {dev:.2f} m, {rest:.2f} m with the reference moved onto "
                f"the figure's floor position; root {100 * sag:.0f} cm below the reference's")
        if d.qpos[2] < self.config.fall_height * self.layout.root_height:
            return "low root", f"root at {d.qpos[2]:.2f} m"
        return None

    @staticmethod
    def _continuous(v_ref: np.ndarray) -> bool:
        """Whether a reference velocity (nv,) is a motion's rather than a jump's (a generator's
        re-seed, a teleport): reset onto it, the figure would fly off and fall again."""
        return (float(np.linalg.norm(v_ref[:3])) <= JUMP_LINEAR_M_S
                and float(np.abs(v_ref[3:]).max(initial=0.0)) <= JUMP_ANGULAR_RAD_S)

    def _deviation(self, q_ref: np.ndarray) -> float:
        """Mean distance (m) of the simulated joints from those of the pose ``q_ref``."""
        rd = self._ref_data
        rd.qpos[:] = q_ref
        mujoco.mj_kinematics(self.model, rd)
        ids = self._site_ids
        return float(np.linalg.norm(self.data.site_xpos[ids] - rd.site_xpos[ids], axis=1).mean())


def track_motion(model_or_skeleton, motion: Motion, config: TrackerConfig | None = None,
                 seconds: float | None = None, progress: bool = False) -> TrackResult:
    """Track a whole Motion (or its first ``seconds``); the :class:`TrackResult`."""
    cfg = config or TrackerConfig()
    tracker = Tracker(model_or_skeleton, motion, cfg)
    frames = None if seconds is None else max(1, int(round(seconds * cfg.fps)))
    return tracker.run(frames, progress=progress)
