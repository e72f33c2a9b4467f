"""MJCF humanoids generated from a BVH :class:`~walknet.bvh.Skeleton`.

One body per skeleton joint that moves something, in the skeleton's hierarchy; three hinges per
body (intrinsic Euler angles, the twist about the bone last, see :func:`_euler_order`) with a
position servo each; a free joint on the body root (Bandai's ``joint_Root`` carrier above Hips is
folded into the world). Joints that move nothing (finger joints at zero offset such as MoDa's
``LeftHandThumb1``, ``LeftHand_End`` tips) get no body: they are merged into their parent and
recorded in :attr:`HumanoidLayout.merged`; a zero-length bone anywhere else is an error.

Frames. The model is built in the skeleton's *mean pose*: each joint's world orientation averaged
over a reference motion with the walker's heading removed (stance frames only for the feet, so
the soles are flat). Every body frame is world-aligned in that pose (x forward, y left, z up), so
body quaternions are identity and the hinges are anatomical axes (y: flexion, x: ab/adduction,
z or x: twist). :class:`BodySpec` stores the fixed rotation from the BVH joint frame to the body
frame and the mean local rotation, which :mod:`physics.frames` uses to convert poses exactly.

Mass and shape. Segment masses, centres of mass and inertias follow de Leva (1996) for the given
body mass and sex (:mod:`physics.anthropometry`); capsules for trunk, head and limbs (radius from
mass at body density, ending at the joints so no shape pokes past its segment), boxes for feet and
toes so a foot rolls heel to toe. Only body-vs-floor contacts exist (no self-collision).

Floor placement. The reference's floor is y = 0: each sole sits the median stance height of its
ankle (and toe joint) below them, so a planted foot's box rests on y = 0 when the data's does. In
the model (qpos0) the root stands at the mean pose's height with the lowest sole on z = 0; the
tracker shifts a take by the few millimetres its planted feet need (:mod:`physics.tracking`).

Gains (:func:`_servo_tables`). A hinge's servo is tuned to the inertia it moves in the mean pose:
its subtree at ``stiffness_hz`` (6 Hz) and, for leg hinges, the rest of the body it carries while
the foot is planted at ``stance_stiffness_hz`` (1.5 Hz), whichever is stiffer; damping is critical
for the subtree. Armature keeps each servo within omega dt <= 0.5 on its own light segment, and
with the implicitfast integrator the damping is implicit, so these gains are stable at 300 Hz.

Contacts. Body shapes touch only the floor, with a contact time constant of three timesteps
(10 ms at 300 Hz; MuJoCo's 20 ms default let a planted foot bounce at ~15 Hz under the stance
servos and creep).
"""
from __future__ import annotations

import html
import json
import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from physics import anthropometry as anth
from physics.frames import UP_TO_Z, motion_to_qpos, vec_to_mj
from walknet.bvh import Motion, Skeleton, forward_kinematics

log = logging.getLogger(__name__)

MIN_BONE_M = 1e-3          # shorter offsets are zero-length bones
MIN_HEIGHT_M, MAX_HEIGHT_M = 1.0, 2.5
MAX_OMEGA_DT = 0.5         # servo frequency x timestep on its own segment (stability)
LAYOUT_KEY = "walknet_layout"
# The free joint's dofs: translation in the world frame, rotation in the root's own frame.
ASSIST_DOFS = ("x", "y", "z", "rx", "ry", "rz")


class ModelBuildError(ValueError):
    """A skeleton (or reference motion) that cannot make a sensible humanoid, with the reason."""


@dataclass
class HumanoidConfig:
    """How to build a humanoid. Defaults: de Leva's male mean subject, 300 Hz physics.

    body_mass:        total mass in kg (the segment masses sum to it exactly).
    sex:              "male" or "female": which de Leva table.
    timestep:         physics step in seconds (10 steps per 30 fps frame).
    stiffness_hz:     natural frequency of every hinge servo on the segments it swings, Hz.
    stance_stiffness_hz: natural frequency of a leg hinge on the body it carries in stance, Hz.
    damping_ratio:    servo damping relative to critical.
    armature_ratio:   hinge armature as a fraction of its own inertia (numerical stiffness aid).
    min_armature:     floor of the armature, kg m^2, for the lightest segments.
    joint_damping:    passive hinge damping, N m s / rad, present even without a tracker.
    range_margin_deg: added on both sides of the corpus range of every hinge.
    density:          kg/m^3, sizes the capsules only.
    friction:         sliding friction of the floor and the body shapes.
    torsional_friction: resistance to spinning about the contact normal, metres (MuJoCo's
                      condim 4; about a contact patch's size). 0 (condim 3, the default): a
                      planted foot pivots freely. Measured on 22 recorded Bandai walks at a 4 Hz
                      assist, 0.02 changes the worst MPJPE only from 4.4 to 4.3 cm, and it made
                      the balance mode (tuned without it) fall on 5 of 7 recorded walks instead of
                      3 of 7, so it is off.
    """

    body_mass: float = 73.0
    sex: str = "male"
    timestep: float = 1.0 / 300.0
    stiffness_hz: float = 6.0
    stance_stiffness_hz: float = 1.5
    damping_ratio: float = 1.0
    armature_ratio: float = 0.05
    min_armature: float = 0.005
    joint_damping: float = 0.5
    range_margin_deg: float = 15.0
    density: float = 1000.0
    friction: float = 1.0
    torsional_friction: float = 0.0

    def validated(self) -> "HumanoidConfig":
        for name in ("body_mass", "timestep", "stiffness_hz", "stance_stiffness_hz",
                     "damping_ratio", "density",
                     "friction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ModelBuildError(f"HumanoidConfig.{name} must be a positive number, got {v!r}")
        for name in ("armature_ratio", "min_armature", "joint_damping", "range_margin_deg",
                     "torsional_friction"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ModelBuildError(f"HumanoidConfig.{name} must be >= 0, got {v!r}")
        if self.sex not in anth.SEXES:
            raise ModelBuildError(f"HumanoidConfig.sex must be one of {anth.SEXES}, "
                                  f"got {self.sex!r}")
        if not 20.0 <= self.body_mass <= 200.0:
            raise ModelBuildError(f"HumanoidConfig.body_mass {self.body_mass} kg is not a human's "
                                  "(20-200 kg)")
        return self


@dataclass
class BodySpec:
    """One body of the humanoid, following skeleton joint ``joint``.

    frame:   (4,) xyzw, the fixed rotation from the BVH joint's frame to the body frame.
    rest:    (4,) xyzw, the joint's local rotation in the mean pose (hinge angles 0).
    order:   intrinsic Euler order of its three hinges (e.g. "YXZ"); unused for the root.
    segment: anthropometric class (physics.anthropometry), side "left"/"right"/None.
    mass:    kg.
    """

    joint: str
    parent: str | None
    segment: str
    side: str | None
    frame: np.ndarray
    rest: np.ndarray
    order: str = "YXZ"
    mass: float = 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["frame"] = np.asarray(self.frame).tolist()
        d["rest"] = np.asarray(self.rest).tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "BodySpec":
        return cls(**{**d, "frame": np.asarray(d["frame"], float),
                      "rest": np.asarray(d["rest"], float)})


@dataclass
class HumanoidLayout:
    """How a humanoid model maps onto its skeleton (stored as JSON inside the MJCF).

    root:     the body root joint (free joint); carriers: joints above it folded into the world.
    bodies:   BodySpecs, root first, in the model's body order (qpos: 7 + 3 per body after it).
    merged:   joint name -> the body joint it rides on (no body of its own).
    sole_geoms: geom names of the feet and toes boxes (floor placement, contacts).
    standing_height: head top above the soles in the mean pose, metres.
    root_height: the root's height in the mean pose (qpos0), metres.
    """

    skeleton: Skeleton
    root: str
    carriers: list[str]
    bodies: list[BodySpec]
    merged: dict[str, str]
    total_mass: float
    standing_height: float
    root_height: float
    sole_geoms: list[str]
    config: dict = field(default_factory=dict)

    @property
    def nq(self) -> int:
        return 7 + 3 * (len(self.bodies) - 1)

    @property
    def nv(self) -> int:
        return 6 + 3 * (len(self.bodies) - 1)

    def body(self, joint: str) -> BodySpec:
        for b in self.bodies:
            if b.joint == joint:
                return b
        raise KeyError(f"no body follows joint {joint!r}")

    def hinge_names(self) -> list[str]:
        return [f"{b.joint}_{ax.lower()}" for b in self.bodies[1:] for ax in b.order]

    def to_dict(self) -> dict:
        return {"skeleton": self.skeleton.to_dict(), "root": self.root,
                "carriers": list(self.carriers), "bodies": [b.to_dict() for b in self.bodies],
                "merged": dict(self.merged), "total_mass": self.total_mass,
                "standing_height": self.standing_height, "root_height": self.root_height,
                "sole_geoms": list(self.sole_geoms), "config": dict(self.config)}

    @classmethod
    def from_dict(cls, d: dict) -> "HumanoidLayout":
        return cls(Skeleton.from_dict(d["skeleton"]), d["root"], list(d["carriers"]),
                   [BodySpec.from_dict(b) for b in d["bodies"]], dict(d["merged"]),
                   float(d["total_mass"]), float(d["standing_height"]), float(d["root_height"]),
                   list(d["sole_geoms"]), dict(d.get("config", {})))


# --------------------------------------------------------------------------------------------
# Joint mapping


@dataclass
class _Plan:
    """Working state of one build (mean pose, segment classes, which joints are bodies)."""

    skeleton: Skeleton
    root: int
    carriers: list[int]
    classes: dict[int, str]
    sides: dict[int, str | None]
    body_joints: list[int]
    merged: dict[int, int]
    world_rot: Rotation = None       # (J,) mean-pose world orientations, library frame
    world_pos: np.ndarray = None     # (J, 3) mean-pose world positions, MuJoCo frame, root at 0
    ankle_height: dict = field(default_factory=dict)   # foot joint -> metres above the floor
    toe_height: dict = field(default_factory=dict)


def _descendants(sk: Skeleton, j: int) -> list[int]:
    out, stack = [], [j]
    while stack:
        k = stack.pop()
        out.append(k)
        stack.extend(reversed(sk.children(k)))
    return out


def map_joints(skeleton: Skeleton) -> _Plan:
    """Segment classes, bodies and merged joints of a skeleton; ModelBuildError when the
    skeleton lacks a human's parts or has a zero-length bone between segments."""
    sk = skeleton
    if sk.up_axis != "y":
        raise ModelBuildError(f"the skeleton's up axis is {sk.up_axis!r}; the humanoid builder "
                              "expects the library's Y-up convention")
    root = sk.root_index()
    carriers, j = [], int(sk.parents[root])
    while j >= 0:
        carriers.insert(0, j)
        j = int(sk.parents[j])
    classes, sides = {}, {}
    for k in _descendants(sk, root):
        classes[k] = "pelvis" if k == root else anth.classify_joint(sk.names[k])
        sides[k] = anth.joint_side(sk.names[k])
        if classes[k] is None:
            raise ModelBuildError(f"cannot tell which body segment joint {sk.names[k]!r} is (its "
                                  "name matches no known pattern such as Spine, Neck, Head, "
                                  "UpperArm_L/LeftArm, Foot_L/LeftFoot)")

    body_joints, merged = [], {}
    for k in _descendants(sk, root):
        if k == root:
            body_joints.append(k)
            continue
        p = int(sk.parents[k])
        cls = classes[k]
        if cls in anth.LEAF_CLASSES or p in merged:
            merged[k] = merged.get(p, p)
            kids = [c for c in sk.children(k) if classes[c] not in anth.LEAF_CLASSES]
            if kids:
                raise ModelBuildError(f"joint {sk.names[k]!r} looks like a finger or tip but has "
                                      f"body segments below it ({[sk.names[c] for c in kids]})")
            continue
        if np.linalg.norm(sk.offsets[k]) < MIN_BONE_M:
            raise ModelBuildError(f"zero-length bone: joint {sk.names[k]!r} sits on its parent "
                                  f"{sk.names[p]!r} (offset "
                                  f"{np.round(sk.offsets[k], 4).tolist()} m)"
                                  "; only finger or tip joints may have a zero offset")
        body_joints.append(k)

    def find(cls, side):
        return [k for k in body_joints if classes[k] == cls and sides[k] == side]

    for side in ("left", "right"):
        for cls, under in (("thigh", "pelvis"), ("shank", "thigh"), ("foot", "shank")):
            found = find(cls, side)
            if len(found) != 1:
                what = "no" if not found else f"{len(found)}"
                raise ModelBuildError(
                    f"{what} {side} {cls} joint{'s' if found else ''} found "
                    f"({[sk.names[k] for k in found]}); a humanoid needs exactly one (named like "
                    f"{_EXAMPLES[cls]}); joints are {sk.names}")
            parent_cls = classes.get(int(sk.parents[found[0]]))
            if parent_cls != under and not (cls == "thigh" and parent_cls == "spine"):
                raise ModelBuildError(f"the {side} {cls} {sk.names[found[0]]!r} hangs on a "
                                      f"{parent_cls} joint, expected under the {under}")
    if not [k for k in body_joints if classes[k] == "head"]:
        raise ModelBuildError(f"no head joint found (named like Head); joints are {sk.names}")
    if not [k for k in body_joints if classes[k] == "spine"]:
        raise ModelBuildError("no spine joint between the pelvis and the head; joints are "
                              f"{sk.names}")
    for k in body_joints:
        if classes[k] in anth.LIMB_CLASSES and sides[k] is None:
            raise ModelBuildError(f"cannot tell the side of {sk.names[k]!r} (expected a left/right "
                                  "marker such as _L, Left)")
    return _Plan(sk, root, carriers, classes, sides, body_joints, merged)


_EXAMPLES = {"thigh": "UpperLeg_L / LeftUpLeg", "shank": "LowerLeg_L / LeftLeg",
             "foot": "Foot_L / LeftFoot"}


# --------------------------------------------------------------------------------------------
# Mean pose


def _rest_motion(sk: Skeleton) -> Motion:
    rot = np.zeros((1, sk.num_joints, 4))
    rot[..., 3] = 1.0
    return Motion(sk, rot, sk.offsets[None].copy(), 30.0, "rest pose")


def _heading_canonicaliser(plan: _Plan, pos: np.ndarray) -> Rotation:
    """(T,) rotations about Y turning each frame's facing direction to +X (library frame).

    Facing: left hip minus right hip, horizontal, crossed with up.
    """
    sk = plan.skeleton
    thigh = {s: next(k for k in plan.body_joints if plan.classes[k] == "thigh"
                     and plan.sides[k] == s) for s in ("left", "right")}
    left = pos[:, thigh["left"]] - pos[:, thigh["right"]]
    left[:, 1] = 0.0
    norm = np.linalg.norm(left, axis=1)
    if np.any(norm < 1e-4):
        raise ModelBuildError(f"{sk.names[thigh['left']]} and {sk.names[thigh['right']]} coincide "
                              "seen from above: cannot tell which way the body faces")
    left /= norm[:, None]
    forward = np.cross(left, [0.0, 1.0, 0.0])
    yaw = np.arctan2(-forward[:, 2], forward[:, 0])
    return Rotation.from_euler("y", -yaw[:, None])


def _stance_frames(pos: np.ndarray, fps: float) -> np.ndarray:
    """(T,) bool: frames where a foot point at (T, 3) is planted (low and slow)."""
    h = pos[:, 1]
    if len(h) < 3:
        return np.ones(len(h), bool)
    speed = np.linalg.norm(np.diff(pos[:, [0, 2]], axis=0), axis=1) * fps
    speed = np.concatenate([speed[:1], np.minimum(speed[1:], speed[:-1]), speed[-1:]])
    stance = (h < np.min(h) + 0.03) & (speed < 0.3)
    return stance if stance.sum() >= 3 else np.ones(len(h), bool)


def _mean_pose(plan: _Plan, reference: Motion | None) -> None:
    sk = plan.skeleton
    ref = reference if reference is not None else _rest_motion(sk)
    if ref.skeleton.names != sk.names:
        raise ModelBuildError("the reference motion's skeleton has other joints than the one being "
                              "built")
    if ref.num_frames < 1 or not np.all(np.isfinite(ref.rotations)):
        raise ModelBuildError("the reference motion is empty or not finite")
    pos, rot = forward_kinematics(sk, ref.rotations, ref.translations)
    canon = _heading_canonicaliser(plan, pos)
    T, J = ref.num_frames, sk.num_joints
    mean = np.zeros((J, 4))
    mean[:, 3] = 1.0
    feet = {}
    for k in plan.body_joints:
        if plan.classes[k] == "foot":
            feet[plan.sides[k]] = _stance_frames(pos[:, k], ref.fps)
    for k in list(plan.body_joints) + list(plan.merged):
        frames = np.ones(T, bool)
        owner = plan.merged.get(k, k)
        if plan.classes[owner] in ("foot", "toes"):
            frames = feet[plan.sides[owner]]
        world = canon[frames] * Rotation.from_quat(rot[frames, k])
        mean[k] = world.mean().as_quat()
    world_rot = Rotation.from_quat(mean)
    # Mean-pose positions from the mean orientations (root at the origin).
    wpos = np.zeros((J, 3))
    for k in _descendants(sk, plan.root):
        if k == plan.root:
            continue
        p = int(sk.parents[k])
        wpos[k] = wpos[p] + world_rot[p].apply(sk.offsets[k])
    plan.world_rot = world_rot
    plan.world_pos = vec_to_mj(wpos)

    for k in plan.body_joints:
        if plan.classes[k] not in ("foot", "toes"):
            continue
        foot = k if plan.classes[k] == "foot" else int(sk.parents[k])
        stance = feet[plan.sides[foot]]
        h = float(np.median(pos[stance, k, 1]))
        (plan.ankle_height if plan.classes[k] == "foot" else plan.toe_height)[k] = h


# --------------------------------------------------------------------------------------------
# Geometry and mass


@dataclass
class _Geom:
    kind: str                 # "capsule" | "box" | "sphere"
    a: np.ndarray = None      # capsule ends (body frame, metres)
    b: np.ndarray = None
    radius: float = 0.0
    center: np.ndarray = None # box centre, half sizes, yaw (body frame)
    half: np.ndarray = None
    yaw: float = 0.0


@dataclass
class _BodyShape:
    joint: int
    segment: str
    length: float             # segment length used for the inertia radii
    proximal: np.ndarray      # segment ends, body frame (for the long axis and CoM)
    distal: np.ndarray
    geoms: list = field(default_factory=list)
    mass: float = 0.0
    com: np.ndarray = None
    inertia: np.ndarray = None   # (3, 3) about the CoM, body frame
    row: str = ""               # de Leva row used


def _main_child(plan: _Plan, k: int) -> int | None:
    """The child that continues the segment's chain (the next trunk joint, the next limb joint)."""
    sk, cls = plan.skeleton, plan.classes[k]
    kids = [c for c in sk.children(k) if c in plan.body_joints]
    nxt = {"pelvis": ("spine",), "spine": ("spine", "neck", "head"), "neck": ("neck", "head"),
           "clavicle": ("upper_arm",), "upper_arm": ("forearm",), "forearm": ("hand",),
           "thigh": ("shank",), "shank": ("foot",), "foot": ("toes",), "toes": ("toes",)}
    for c in kids:
        if plan.classes[c] in nxt.get(cls, ()):
            return c
    return None


def _end_site(plan: _Plan, k: int) -> np.ndarray | None:
    """The world (MuJoCo frame) vector of k's End Site, or of a merged tip below it; None if
    every such is shorter than 1 cm."""
    sk = plan.skeleton
    best = None
    cands = [(k, sk.end_sites.get(k))] + [(m, sk.offsets[m]) for m, o in plan.merged.items()
                                          if o == k and plan.classes[m] == "end"]
    for j, off in cands:
        if off is None or np.linalg.norm(off) < 0.01:
            continue
        parent = j if j == k else int(sk.parents[j])
        v = vec_to_mj(plan.world_rot[parent].apply(off))
        if best is None or np.linalg.norm(v) > np.linalg.norm(best):
            best = v
    return best


def _stature_estimate(plan: _Plan) -> float:
    """Stature from the hip joints' height (Drillis & Contini), to size parts the skeleton lacks."""
    thighs = [k for k in plan.body_joints if plan.classes[k] == "thigh"]
    feet = [k for k in plan.body_joints if plan.classes[k] == "foot"]
    hip = np.mean([plan.world_pos[k, 2] for k in thighs])
    sole = min(plan.world_pos[k, 2] - plan.ankle_height[k] for k in feet)
    return float((hip - sole) / anth.HIP_JOINT_HEIGHT)


def _shapes(plan: _Plan, config: HumanoidConfig) -> tuple[dict[int, _BodyShape], float]:
    sk = plan.skeleton
    P = plan.world_pos
    H = _stature_estimate(plan)
    if not MIN_HEIGHT_M <= H <= MAX_HEIGHT_M:
        raise ModelBuildError(_scale_message(H, sk.scale))
    for k, h in list(plan.ankle_height.items()) + list(plan.toe_height.items()):
        if not 0.0 < h < 0.15 * H:
            raise ModelBuildError(
                f"{sk.names[k]} stands {h:.3f} m above y = 0 when planted; the builder expects "
                "the reference's floor at y = 0 (pass a reference motion that walks on it)")
    shapes: dict[int, _BodyShape] = {}
    up = np.array([0.0, 0.0, 1.0])
    for k in plan.body_joints:
        cls = plan.classes[k]
        child = _main_child(plan, k)
        here = P[k]
        if cls == "pelvis":
            thighs = [c for c in sk.children(k) if plan.classes.get(c) == "thigh"]
            spine = child if child is not None else next(
                c for c in _descendants(sk, k) if plan.classes.get(c) == "spine")
            bottom = np.mean([P[c] for c in thighs], axis=0) - here
            proximal, distal = P[spine] - here, bottom
        elif child is not None:
            proximal, distal = np.zeros(3), P[child] - here
        else:
            tip = _end_site(plan, k)
            if tip is None:
                # No End Site: the segment continues its parent bone's direction, with an
                # anthropometric length (head to the vertex, the hand to the fingertip).
                direction = P[k] - P[int(sk.parents[k])]
                direction /= np.linalg.norm(direction)
                if cls == "head":
                    top = H - (P[k, 2] - min(P[f, 2] - plan.ankle_height[f]
                                             for f in plan.ankle_height))
                    length = max(top, 0.1)
                    direction = up
                elif cls == "toes":
                    length = None  # sized with the foot below
                    direction = None
                elif cls in _FALLBACK_ROWS:
                    length = anth.segment_params(cls, config.sex).length * H
                else:
                    raise ModelBuildError(f"{sk.names[k]} ends its chain without an End Site: "
                                          "cannot tell how long that segment is")
                tip = None if direction is None else direction * length
            proximal, distal = np.zeros(3), tip
        shapes[k] = _BodyShape(k, cls, 0.0, proximal, distal)

    _feet_shapes(plan, shapes, H, config)
    for k, s in shapes.items():
        if s.segment not in ("foot", "toes"):
            s.length = float(np.linalg.norm(s.distal - s.proximal))
    return shapes, H


_FALLBACK_ROWS = ("hand", "upper_arm", "forearm", "thigh", "shank")


def _scale_message(height: float, scale: float) -> str:
    msg = (f"the skeleton stands about {height:.2f} m tall, far from a human's "
           f"{MIN_HEIGHT_M}-{MAX_HEIGHT_M} m (read with scale={scale} m per file unit)")
    for unit, s in (("inches", 0.0254), ("millimetres", 0.001), ("centimetres", 0.01),
                    ("metres", 1.0)):
        fixed = height / scale * s
        if abs(s - scale) > 1e-9 and MIN_HEIGHT_M <= fixed <= MAX_HEIGHT_M:
            msg += f"; if the file is in {unit}, read it with scale={s} ({fixed:.2f} m)"
            break
    return msg


def _feet_shapes(plan: _Plan, shapes: dict, H: float, config: HumanoidConfig) -> None:
    """Boxes for each foot and its toes, soles on the floor in the mean pose."""
    P = plan.world_pos
    row = anth.segment_params("foot", config.sex)
    foot_len = row.length * H
    width = anth.FOOT_WIDTH * H
    heel = anth.HEEL_FRACTION * foot_len
    for f in [k for k in plan.body_joints if plan.classes[k] == "foot"]:
        toe = _main_child(plan, f)
        ha = plan.ankle_height[f]
        if toe is None:
            fwd = np.array([1.0, 0.0, 0.0])
            reach = foot_len - heel
        else:
            v = P[toe] - P[f]
            fwd = np.array([v[0], v[1], 0.0]) / max(np.hypot(v[0], v[1]), 1e-9)
            reach = float(np.dot(v, fwd))
        yaw = float(np.arctan2(fwd[1], fwd[0]))
        side = np.array([-fwd[1], fwd[0], 0.0])
        back, front = -heel, reach
        thick = ha
        center = fwd * (back + front) / 2 + np.array([0, 0, -ha + thick / 2])
        if toe is not None:
            center += side * np.dot(P[toe] - P[f], side) / 2
        s = shapes[f]
        s.geoms = [_Geom("box", center=center, half=np.array([(front - back) / 2, width / 2,
                                                                thick / 2]), yaw=yaw)]
        s.proximal, s.distal = fwd * back, fwd * front
        s.length = front - back
        if toe is None:
            continue
        ht = plan.toe_height[toe]
        tip = _end_site(plan, toe)
        toe_len = (float(np.dot(tip, fwd)) if tip is not None
                   else max(foot_len - heel - reach, 0.3 * reach))
        toe_len = max(toe_len, 0.02)
        tthick = min(ht * 1.5, ha)
        tcenter = fwd * toe_len / 2 + np.array([0, 0, -ht + tthick / 2])
        t = shapes[toe]
        t.geoms = [_Geom("box", center=tcenter, half=np.array([toe_len / 2, width / 2,
                                                                 tthick / 2]), yaw=yaw)]
        t.proximal, t.distal = np.zeros(3), fwd * toe_len
        t.length = toe_len


def _box_inertia(mass: float, half: np.ndarray, yaw: float) -> np.ndarray:
    d = 2 * half
    I = mass / 12.0 * np.diag([d[1] ** 2 + d[2] ** 2, d[0] ** 2 + d[2] ** 2, d[0] ** 2 + d[1] ** 2])
    R = Rotation.from_euler("z", yaw).as_matrix()
    return R @ I @ R.T


def _segment_inertia(mass: float, long_axis: np.ndarray, length: float,
                     row: anth.SegmentParams) -> np.ndarray:
    """(3, 3) inertia about the CoM, body frame: de Leva's radii with the long axis along the
    segment, the antero-posterior / medio-lateral ones on the remaining body axes in order."""
    u = long_axis / np.linalg.norm(long_axis)
    axes = np.eye(3)
    rest = [axes[i] for i in range(3) if i != int(np.argmax(np.abs(u)))]
    a1 = rest[0] - np.dot(rest[0], u) * u
    a1 /= np.linalg.norm(a1)
    a2 = np.cross(u, a1)
    sag, trans, lng = anth.principal_inertia(mass, length, row)
    return sag * np.outer(a1, a1) + trans * np.outer(a2, a2) + lng * np.outer(u, u)


def _masses(plan: _Plan, shapes: dict[int, _BodyShape], config: HumanoidConfig) -> None:
    sex, M = config.sex, config.body_mass
    table = anth.DE_LEVA[sex]
    by = {}
    for k, s in shapes.items():
        by.setdefault(s.segment, []).append(k)

    def chain_order(ks):  # bottom to top: by depth in the hierarchy
        return sorted(ks, key=lambda k: _depth(plan.skeleton, k))

    share: dict[int, tuple[str, float]] = {}
    share[by["pelvis"][0]] = ("lower_trunk", table["lower_trunk"].mass)
    spines = chain_order(by["spine"])
    split = anth.trunk_split(len(spines), sex)
    clav = by.get("clavicle", [])
    for k, (row, m) in zip(spines, split):
        share[k] = (row, m)
    if clav:
        top = spines[-1]
        row, m = share[top]
        taken = anth.CLAVICLE_SHARE_OF_UPPER_TRUNK * table["upper_trunk"].mass
        share[top] = (row, m - taken * len(clav))
        for k in clav:
            share[k] = ("upper_trunk", taken)
    heads = chain_order(by.get("neck", []) + by["head"])
    total_len = sum(shapes[k].length for k in heads)
    for k in heads:
        share[k] = ("head", table["head"].mass * shapes[k].length / total_len)
    for cls in ("upper_arm", "forearm", "hand", "thigh", "shank"):
        for k in by.get(cls, []):
            share[k] = (cls, table[cls].mass)
    for f in by["foot"]:
        toes = _main_child(plan, f)
        m = table["foot"].mass
        if toes is None:
            share[f] = ("foot", m)
            continue
        lt, lf = shapes[toes].length, shapes[f].length
        share[f] = ("foot", m * lf / (lf + lt))
        share[toes] = ("foot", m * lt / (lf + lt))
    total = sum(m for _, m in share.values())
    if abs(total - 1.0) > 1e-3:
        # A skeleton without arms (or hands) loses those segments: the rest scale up evenly.
        log.info("segments cover %.1f%% of de Leva's body; scaling them to the full mass",
                 100 * total)
    for k, s in shapes.items():
        row_name, frac = share[k]
        s.row = row_name
        s.mass = M * frac / total
        row = table[row_name]
        if s.segment in ("foot", "toes"):
            g = s.geoms[0]
            s.com = g.center.copy()
            s.inertia = _box_inertia(s.mass, g.half, g.yaw)
            continue
        top_first = s.segment in anth.TRUNK_CLASSES
        if top_first:
            top, bottom = ((s.proximal, s.distal) if s.segment == "pelvis"
                           else (s.distal, s.proximal))
            s.com = top + row.com * (bottom - top)
        else:
            s.com = s.proximal + row.com * (s.distal - s.proximal)
        s.inertia = _segment_inertia(s.mass, s.distal - s.proximal, s.length, row)


def _depth(sk: Skeleton, k: int) -> int:
    d = 0
    while sk.parents[k] >= 0:
        k = int(sk.parents[k])
        d += 1
    return d


def _capsules(plan: _Plan, shapes: dict[int, _BodyShape], config: HumanoidConfig) -> None:
    r_max = {"pelvis": 0.12, "spine": 0.12, "neck": 0.06, "head": 0.10, "clavicle": 0.05,
             "upper_arm": 0.06, "forearm": 0.05, "hand": 0.04, "thigh": 0.09, "shank": 0.065}
    for k, s in shapes.items():
        if s.segment in ("foot", "toes"):
            continue
        a, b = s.proximal, s.distal
        L = float(np.linalg.norm(b - a))
        r = min(anth.capsule_radius(s.mass, L, config.density), r_max[s.segment], 0.45 * L)
        r = max(r, 0.01)
        u = (b - a) / L
        # Caps end at the segment's ends, so no shape reaches past a joint or a tip.
        s.geoms = [_Geom("capsule", a=a + r * u, b=b - r * u, radius=r)]


# --------------------------------------------------------------------------------------------
# Hinges


def _euler_order(bone: np.ndarray) -> str:
    """Intrinsic order of a body's three hinges: flexion about y (lateral) first, twist about
    the bone's own axis last, so the middle angle (where Euler angles lock) is the small
    ab/adduction. A lateral bone (clavicle) twists about y: elevation x, protraction z."""
    axis = int(np.argmax(np.abs(bone)))
    return {0: "YZX", 1: "XZY", 2: "YXZ"}[axis]


def joint_ranges(motions, layout: HumanoidLayout,
                 margin_deg: float = 15.0) -> dict[str, np.ndarray]:
    """Per body joint name: (3, 2) hinge ranges in radians (lo, hi per hinge, in ``order``),
    the extremes over ``motions`` widened by ``margin_deg`` on each side, within [-pi, pi].

    motions: Motions on the layout's skeleton (matched by joint names).
    """
    motions = list(motions)
    if not motions:
        raise ValueError("joint_ranges needs at least one motion")
    lo = np.full(layout.nq - 7, np.inf)
    hi = np.full(layout.nq - 7, -np.inf)
    for m in motions:
        if m.skeleton.names != layout.skeleton.names:
            raise ValueError(f"{m.source or 'a motion'} has other joints than the humanoid's "
                             "skeleton")
        q = motion_to_qpos(layout, m.rotations, m.translations)[:, 7:]
        # Unwrapping may carry a long take past +-pi; ranges are about the wrapped angle.
        q = (q + np.pi) % (2 * np.pi) - np.pi
        lo = np.minimum(lo, q.min(axis=0))
        hi = np.maximum(hi, q.max(axis=0))
    margin = np.deg2rad(margin_deg)
    lo = np.maximum(lo - margin, -np.pi)
    hi = np.minimum(hi + margin, np.pi)
    out = {}
    for k, b in enumerate(layout.bodies[1:]):
        out[b.joint] = np.stack([lo[3 * k: 3 * k + 3], hi[3 * k: 3 * k + 3]], axis=1)
    return out


# --------------------------------------------------------------------------------------------
# Planning and writing


def plan_humanoid(skeleton: Skeleton, config: HumanoidConfig | None = None,
                  reference: Motion | None = None) -> tuple[HumanoidLayout, dict]:
    """The layout of the humanoid for ``skeleton`` and the shapes to write.

    reference: a motion of that skeleton walking on the floor y = 0 (its mean pose shapes the
    model); None uses the skeleton's rest pose, which must then stand upright on y = 0.
    """
    config = (config or HumanoidConfig()).validated()
    plan = map_joints(skeleton)
    _mean_pose(plan, reference)
    shapes, stature = _shapes(plan, config)
    _masses(plan, shapes, config)
    _capsules(plan, shapes, config)

    sk = skeleton
    Q = {}
    for k in plan.body_joints:
        # Body frame = world axes in the mean pose: Q = (UP_TO_Z * W)^-1.
        Q[k] = (UP_TO_Z * plan.world_rot[k]).inv()
    bodies = []
    for k in plan.body_joints:
        p = int(sk.parents[k])
        if k == plan.root:
            rest = plan.world_rot[k]
        else:
            rest = plan.world_rot[p].inv() * plan.world_rot[k]
        bone = shapes[k].distal - shapes[k].proximal
        bodies.append(BodySpec(sk.names[k], None if k == plan.root else sk.names[p],
                               plan.classes[k], plan.sides[k], Q[k].as_quat(), rest.as_quat(),
                               _euler_order(bone), float(shapes[k].mass)))
    # Lowest sole in the mean pose sets the root height.
    sole = min(plan.world_pos[k, 2] - h for k, h in
               list(plan.ankle_height.items()) + list(plan.toe_height.items()))
    root_height = float(-sole)
    head = [k for k in plan.body_joints if plan.classes[k] == "head"][0]
    g = shapes[head].geoms[0]
    head_top = plan.world_pos[head, 2] + max(g.a[2], g.b[2]) + g.radius
    layout = HumanoidLayout(
        skeleton=sk, root=sk.names[plan.root], carriers=[sk.names[c] for c in plan.carriers],
        bodies=bodies, merged={sk.names[m]: sk.names[o] for m, o in plan.merged.items()},
        total_mass=float(sum(s.mass for s in shapes.values())),
        standing_height=float(head_top + root_height), root_height=root_height,
        sole_geoms=[f"geom_{sk.names[k]}" for k in plan.body_joints
                    if plan.classes[k] in ("foot", "toes")],
        config=asdict(config))
    if not MIN_HEIGHT_M <= layout.standing_height <= MAX_HEIGHT_M:
        raise ModelBuildError(_scale_message(layout.standing_height, sk.scale))
    log.debug("stature estimate %.3f m, standing height %.3f m", stature, layout.standing_height)
    return layout, {"plan": plan, "shapes": shapes}


def _f(x) -> str:
    vals = np.atleast_1d(np.asarray(x, dtype=float))
    return " ".join(f"{v:.6f}".rstrip("0").rstrip(".") if abs(v) >= 5e-7 else "0" for v in vals)


def _quat_wxyz_from_yaw(yaw: float) -> str:
    return _f([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _xml(layout: HumanoidLayout, parts: dict, ranges: dict | None, gains: dict | None,
         armature: dict | None) -> str:
    plan: _Plan = parts["plan"]
    shapes = parts["shapes"]
    sk = layout.skeleton
    cfg = HumanoidConfig(**layout.config)
    P = plan.world_pos
    root = ET.Element("mujoco", model=f"walknet_{sk.fingerprint()}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=_f(cfg.timestep), integrator="implicitfast",
                  solver="Newton", iterations="30", ls_iterations="10")
    default = ET.SubElement(root, "default")
    ET.SubElement(default, "joint", damping=_f(cfg.joint_damping))
    # Contacts three timesteps stiff (MuJoCo's floor is two): with the default 0.02 s a planted
    # foot under the stiff stance servos bounces on the floor at ~15 Hz and creeps.
    ET.SubElement(default, "geom", contype="1", conaffinity="0",
                  condim="4" if cfg.torsional_friction > 0 else "3",
                  friction=f"{_f(cfg.friction)} {_f(cfg.torsional_friction or 0.005)} 0.0001",
                  solref=f"{_f(3 * cfg.timestep)} 1", rgba="0.75 0.6 0.5 1")
    ET.SubElement(default, "site", size="0.01", rgba="1 0.2 0.2 0.5", group="4")
    ET.SubElement(default, "position", ctrllimited="false")
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", name="grid", type="2d", builtin="checker", width="512",
                  height="512", rgb1="0.35 0.38 0.42", rgb2="0.45 0.48 0.52")
    ET.SubElement(asset, "material", name="floor", texture="grid", texrepeat="20 20")
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", name="sun", pos="0 0 6", dir="0 0 -1", directional="true")
    ET.SubElement(world, "geom", name="floor", type="plane", size="60 60 0.1", material="floor",
                  contype="0", conaffinity="1", solref=f"{_f(3 * cfg.timestep)} 1")

    elems = {}
    sites_of = {k: [k] for k in plan.body_joints}
    for m, o in plan.merged.items():
        sites_of[o].append(m)
    for k in plan.body_joints:
        name = sk.names[k]
        if k == plan.root:
            parent_el, pos = world, P[k] + np.array([0, 0, layout.root_height])
        else:
            p = int(sk.parents[k])
            parent_el, pos = elems[p], P[k] - P[p]
        body = ET.SubElement(parent_el, "body", name=name, pos=_f(pos))
        elems[k] = body
        s = shapes[k]
        I = s.inertia
        ET.SubElement(body, "inertial", pos=_f(s.com), mass=_f(s.mass),
                      fullinertia=_f([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]))
        if k == plan.root:
            ET.SubElement(body, "freejoint", name="root")
        else:
            spec = layout.body(name)
            for i, ax in enumerate(spec.order):
                axis = {"X": "1 0 0", "Y": "0 1 0", "Z": "0 0 1"}[ax]
                jname = f"{name}_{ax.lower()}"
                attrs = {"name": jname, "type": "hinge", "axis": axis}
                if armature:
                    attrs["armature"] = _f(armature[jname])
                if ranges and name in ranges:
                    attrs["range"] = _f(ranges[name][i])
                ET.SubElement(body, "joint", **attrs)
        for g in s.geoms:
            gname = f"geom_{name}"
            if g.kind == "capsule":
                ET.SubElement(body, "geom", name=gname, type="capsule",
                              fromto=_f(np.concatenate([g.a, g.b])), size=_f(g.radius))
            else:
                ET.SubElement(body, "geom", name=gname, type="box", pos=_f(g.center),
                              size=_f(g.half), quat=_quat_wxyz_from_yaw(g.yaw),
                              rgba="0.45 0.35 0.3 1")
        for j in sites_of[k]:
            ET.SubElement(body, "site", name=f"site_{sk.names[j]}", pos=_f(P[j] - P[k]))

    if gains:
        act = ET.SubElement(root, "actuator")
        for jname in layout.hinge_names():
            kp, kv = gains[jname]
            ET.SubElement(act, "position", name=f"servo_{jname}", joint=jname, kp=_f(kp),
                          kv=_f(kv))
        # The tracker's assist mode drives the free root through these velocity servos (their
        # damping is integrated implicitly, which a wrench through xfrc_applied is not); off (kv
        # 0) unless a tracker turns them on.
        for i, dof in enumerate(ASSIST_DOFS):
            gear = ["0"] * 6
            gear[i] = "1"
            ET.SubElement(act, "velocity", name=f"assist_{dof}", joint="root", gear=" ".join(gear),
                          kv="0")
    custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "numeric", name="walknet_total_mass", data=_f(layout.total_mass))
    ET.SubElement(custom, "numeric", name="walknet_standing_height",
                  data=_f(layout.standing_height))
    ET.SubElement(custom, "numeric", name="walknet_root_height", data=_f(layout.root_height))
    ET.SubElement(custom, "text", name=LAYOUT_KEY,
                  data=json.dumps(layout.to_dict(), separators=(",", ":")))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


# Hinges that carry the body while a foot is planted (the toes too: at push-off they carry it).
LEG_SEGMENTS = ("thigh", "shank", "foot", "toes")


def _load_inertia(model: mujoco.MjModel, data: mujoco.MjData, joint: int) -> float:
    """Inertia in kg m^2 of everything *outside* the hinge's subtree about the hinge axis: what
    a leg joint turns when its foot is planted (data: kinematics computed)."""
    body = int(model.jnt_bodyid[joint])
    inside = np.zeros(model.nbody, bool)
    for b in range(1, model.nbody):
        k = b
        while k > 0 and k != body:
            k = int(model.body_parentid[k])
        inside[b] = k == body
    axis, anchor = data.xaxis[joint], data.xanchor[joint]
    total = 0.0
    for b in np.flatnonzero(~inside)[1:]:  # not the world
        r = data.xipos[b] - anchor
        r_perp = r - np.dot(r, axis) * axis
        R = data.ximat[b].reshape(3, 3)
        a_local = R.T @ axis
        total += (model.body_mass[b] * float(r_perp @ r_perp)
                  + float(a_local @ (model.body_inertia[b] * a_local)))
    return total


def _servo_tables(layout: HumanoidLayout, parts: dict, ranges) -> tuple[dict, dict]:
    """Armature and (kp, kv) per hinge from the inertia each hinge moves in the mean pose.

    A hinge swings its subtree (the diagonal I_s of the joint-space inertia matrix) at
    ``stiffness_hz``; a leg hinge also carries the rest of the body (inertia I_l about the hinge)
    while its foot is planted, which it holds at ``stance_stiffness_hz``: kp = max(I_s w_s^2,
    I_l w_l^2) (without the stance term an ankle tuned to the foot alone folds under the body's
    weight; at 1.5 Hz the ankle holds several times the m g h an inverted pendulum needs). The
    damping is critical for the swinging segments, 2 zeta sqrt(kp I_s): damped for the larger
    stance inertia, a foot knocked off the floor would creep back over tenths of a second. It
    never drops below kp dt / 2, above which the semi-implicit step with implicit damping is
    stable for any stiffness.
    """
    cfg = HumanoidConfig(**layout.config)
    draft = mujoco.MjModel.from_xml_string(_xml(layout, parts, ranges, None, None))
    data = mujoco.MjData(draft)
    mujoco.mj_forward(draft, data)
    M = np.zeros((draft.nv, draft.nv))
    mujoco.mj_fullM(draft, data, M)
    armature, gains = {}, {}
    w_s = 2 * np.pi * cfg.stiffness_hz
    w_l = 2 * np.pi * cfg.stance_stiffness_hz
    for name in layout.hinge_names():
        jid = draft.joint(name).id
        dof = draft.jnt_dofadr[jid]
        swing = M[dof, dof]
        kp = swing * w_s ** 2
        body = layout.body(name.rsplit("_", 1)[0])
        if body.segment in LEG_SEGMENTS:
            # The largest load over the body's three hinges: a planted foot twists the ankle
            # about the vertical too, with the whole body's push behind it.
            load = max(_load_inertia(draft, data, draft.joint(f"{body.joint}_{a.lower()}").id)
                       for a in body.order)
            kp = max(kp, load * w_l ** 2)
        # Armature keeps the servo's frequency on its own light segment within omega dt <=
        # MAX_OMEGA_DT, where the explicit stiffness term stays stable and quiet.
        arm = max(cfg.armature_ratio * swing, cfg.min_armature,
                  kp * (cfg.timestep / MAX_OMEGA_DT) ** 2 - swing)
        armature[name] = arm
        swing += arm
        kv = 2 * cfg.damping_ratio * np.sqrt(kp * swing)
        gains[name] = (kp, max(kv, kp * cfg.timestep / 2))
    return armature, gains


def build_humanoid(skeleton: Skeleton, config: HumanoidConfig | None = None,
                   reference: Motion | None = None, ranges: dict | None = None) -> str:
    """The MJCF XML of a humanoid for ``skeleton`` (see the module docstring).

    config:    HumanoidConfig (mass in kg, sex, timestep, servo and range settings).
    reference: a walking Motion of the skeleton on the floor y = 0; None: the rest pose.
    ranges:    :func:`joint_ranges` output; None computes them from ``reference`` (unlimited
               hinges when there is no reference, logged).
    Raises ModelBuildError (a ValueError) for skeletons that cannot make a humanoid.
    """
    layout, parts = plan_humanoid(skeleton, config, reference)
    if ranges is None:
        if reference is not None and reference.num_frames > 1:
            ranges = joint_ranges([reference], layout, layout.config["range_margin_deg"])
        else:
            log.warning("no reference motion: the humanoid's hinges have no range limits")
    armature, gains = _servo_tables(layout, parts, ranges)
    xml = _xml(layout, parts, ranges, gains, armature)
    mujoco.MjModel.from_xml_string(xml)  # a broken model fails here, not in a user's hands
    return xml


# --------------------------------------------------------------------------------------------
# Loading


@dataclass
class Humanoid:
    """A compiled humanoid and its mapping onto the skeleton.

    site_ids: (J,) MuJoCo site id of every skeleton joint below the carriers (-1 for carriers).
    """

    model: mujoco.MjModel
    layout: HumanoidLayout
    site_ids: np.ndarray
    xml: str = ""

    @property
    def skeleton(self) -> Skeleton:
        return self.layout.skeleton

    @property
    def total_mass(self) -> float:
        return float(self.model.body_mass.sum())

    @classmethod
    def from_xml(cls, xml: str) -> "Humanoid":
        return cls.from_model(mujoco.MjModel.from_xml_string(xml), xml)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, xml: str = "") -> "Humanoid":
        tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, LAYOUT_KEY)
        if tid < 0:
            raise ModelBuildError(f"this MuJoCo model carries no {LAYOUT_KEY!r} text: it was not "
                                  "built by physics.mjcf.build_humanoid")
        adr, size = model.text_adr[tid], model.text_size[tid]
        raw = bytes(model.text_data[adr: adr + size - 1]).decode()
        layout = HumanoidLayout.from_dict(json.loads(raw))
        names = layout.hinge_names()
        for i, n in enumerate(names):
            jid = model.joint(n).id
            if model.jnt_qposadr[jid] != 7 + i:
                raise ModelBuildError(f"joint {n} is at qpos {model.jnt_qposadr[jid]}, expected "
                                      f"{7 + i}: the model does not match its layout")
        sk = layout.skeleton
        site_ids = np.full(sk.num_joints, -1)
        for j, name in enumerate(sk.names):
            if name in layout.carriers:
                continue
            try:
                site_ids[j] = model.site(f"site_{name}").id
            except KeyError:  # a joint outside the body root's tree
                pass
        return cls(model, layout, site_ids, xml)


def load_humanoid(source) -> Humanoid:
    """A :class:`Humanoid` from a path to an MJCF file, an XML string, a MjModel or a Humanoid."""
    if isinstance(source, Humanoid):
        return source
    if isinstance(source, mujoco.MjModel):
        return Humanoid.from_model(source)
    if isinstance(source, (str, Path)) and not str(source).lstrip().startswith("<"):
        path = Path(source)
        if not path.exists():
            raise FileNotFoundError(f"no MJCF file at {path}")
        return Humanoid.from_xml(path.read_text())
    return Humanoid.from_xml(str(source))


# --------------------------------------------------------------------------------------------
# Shipped models

MODELS_DIR = Path(__file__).resolve().parents[1] / "models_xml"


def same_body(a: Skeleton, b: Skeleton, tol: float = 1e-3) -> bool:
    """Whether two skeletons have the same joints and bones (offsets within ``tol`` metres).

    The body root's and its carriers' offsets are left out: takes of one actor differ there
    (Bandai's Hips OFFSET) while the body is the same.
    """
    if a.names != b.names or not np.array_equal(a.parents, b.parents):
        return False
    root = a.root_index()
    skip = {root}
    j = int(a.parents[root])
    while j >= 0:
        skip.add(j)
        j = int(a.parents[j])
    keep = [k for k in range(a.num_joints) if k not in skip]
    return bool(np.all(np.abs(a.offsets[keep] - b.offsets[keep]) <= tol))


def find_model(skeleton: Skeleton, folder: Path | None = None) -> Path | None:
    """The shipped model (``models_xml/*.xml``) built for this skeleton's body, or None.

    Reads each file's layout JSON straight from the text (much cheaper than compiling); a file
    that is not a humanoid of this builder is skipped.
    """
    folder = Path(folder) if folder is not None else MODELS_DIR
    key = f'name="{LAYOUT_KEY}" data="'
    for path in sorted(folder.glob("*.xml")):
        try:
            text = path.read_text()
            raw = text[text.index(key) + len(key):]
            layout = json.loads(html.unescape(raw[: raw.index('"')]))
            found = Skeleton.from_dict(layout["skeleton"])
        except (OSError, ValueError, KeyError):
            continue
        if same_body(found, skeleton):
            return path
    return None
