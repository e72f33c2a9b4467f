"""MJCF humanoids generated from a BVH :class:`~walknet.bvh.Skeleton`.

(:mod:`physics.bodyplan` decides which joint is which segment, the mean pose and each body's
shapes and masses; this module turns that plan into bodies, hinges, servos and the XML.)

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

from physics import anthropometry as anth
from physics.bodyplan import (MAX_HEIGHT_M, MIN_HEIGHT_M, BodyPlan, ModelBuildError, add_capsules,
                              body_shapes, map_joints, scale_message, set_masses, set_mean_pose)
from physics.frames import UP_TO_Z, motion_to_qpos
from walknet.bvh import Motion, Skeleton

log = logging.getLogger(__name__)

MAX_OMEGA_DT = 0.5         # servo frequency x timestep on its own segment (stability)
LAYOUT_KEY = "walknet_layout"
# The free joint's dofs: translation in the world frame, rotation in the root's own frame.
ASSIST_DOFS = ("x", "y", "z", "rx", "ry", "rz")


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
                      3 of 7, so it is off. Measured again on December 22 with the noslip pass
                      (0.02 against 0): the 22 recorded walks of tracking_table.txt 22 of 22
                      either way, the physics feet sliding 4.1 against 4.7 cm/s, pushes 44 of
                      44 against 43, but MPJPE median 4.2 against 3.6 cm (13 under 5 cm against
                      15); the 26 generated walks (20 s) 149 falls against 136. Still off.
    sole_timeconst:   contact time constant (MuJoCo solref, s) of the foot and toe boxes; MuJoCo
                      averages it with the floor's (3 timesteps, 0.01 s), so their contacts get
                      0.02 s at the default. Why
                      softer than the body's: a rigid box foot stands on one or two of its
                      corners in most of a stance (in 60-93% of the balance controller's solves
                      on recorded walks, a single corner in 23-69%), where a sole of shoe and
                      tissue yields a few millimetres and stands on its face; the centre of
                      pressure then has the sole to move on. Measured against 0.01 s, the
                      body's: physics/balance.py, the note on BalanceConfig.w_foot_stance.
    noslip_iterations: iterations of MuJoCo's noslip solver after each step (0: off). MuJoCo's
                      soft contacts let a loaded foot creep over the floor a little; the noslip
                      pass removes that slip from the friction forces. Measured at 10 against 0
                      on the 22 recorded walks of benchmarks/results/tracking_table.txt (balance
                      mode): the physics feet slide 4.7 instead of 5.9 cm/s (median), MPJPE
                      median 3.6 instead of 4.0 cm (worst 9.8, 13.4), pushes survived 43 of 44
                      (42), no walk falls either way; the 26 generated walks of
                      bench_balance.py --generated (20 s) fall 136 times instead of 145. On those
                      26 walks 30 iterations fell 139 times and elliptic friction cones with
                      impratio 10 on top of 10 iterations 141 (135 as set, with the generator's
                      freeze watchdog): neither kept.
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
    sole_timeconst: float = 0.03
    noslip_iterations: int = 10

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
        if not (isinstance(self.sole_timeconst, (int, float))
                and math.isfinite(self.sole_timeconst)
                and self.sole_timeconst >= 2 * self.timestep):
            raise ModelBuildError(f"HumanoidConfig.sole_timeconst must be at least two timesteps "
                                  f"({2 * self.timestep:g} s; MuJoCo's contacts are unstable "
                                  f"below), got {self.sole_timeconst!r}")
        if not (isinstance(self.noslip_iterations, int) and not isinstance(
                self.noslip_iterations, bool) and self.noslip_iterations >= 0):
            raise ModelBuildError(f"HumanoidConfig.noslip_iterations must be an integer >= 0, "
                                  f"got {self.noslip_iterations!r}")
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
    set_mean_pose(plan, reference)
    shapes, stature = body_shapes(plan, config)
    set_masses(plan, shapes, config)
    add_capsules(plan, shapes, config)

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
        raise ModelBuildError(scale_message(layout.standing_height, sk.scale))
    log.debug("stature estimate %.3f m, standing height %.3f m", stature, layout.standing_height)
    return layout, {"plan": plan, "shapes": shapes}


def _f(x) -> str:
    vals = np.atleast_1d(np.asarray(x, dtype=float))
    return " ".join(f"{v:.6f}".rstrip("0").rstrip(".") if abs(v) >= 5e-7 else "0" for v in vals)


def _quat_wxyz_from_yaw(yaw: float) -> str:
    return _f([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _xml(layout: HumanoidLayout, parts: dict, ranges: dict | None, gains: dict | None,
         armature: dict | None) -> str:
    plan: BodyPlan = parts["plan"]
    shapes = parts["shapes"]
    sk = layout.skeleton
    cfg = HumanoidConfig(**layout.config)
    P = plan.world_pos
    root = ET.Element("mujoco", model=f"walknet_{sk.fingerprint()}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=_f(cfg.timestep), integrator="implicitfast",
                  solver="Newton", iterations="30", ls_iterations="10",
                  noslip_iterations=str(cfg.noslip_iterations))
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
                              solref=f"{_f(cfg.sole_timeconst)} 1", rgba="0.45 0.35 0.3 1")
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
