"""How a BVH skeleton becomes a humanoid's bodies: which joint is which segment, the mean pose
the model is built in, and each body's shapes, mass and inertia. :mod:`physics.mjcf` writes the
result as MJCF (its module docstring explains the frames, shapes and masses chosen here).

Everything here works on one build's :class:`BodyPlan`; a skeleton that cannot make a sensible
humanoid raises :class:`ModelBuildError` with the reason.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from physics import anthropometry as anth
from physics.frames import vec_to_mj
from walknet.bvh import Motion, Skeleton, forward_kinematics

if TYPE_CHECKING:
    from physics.mjcf import HumanoidConfig

log = logging.getLogger(__name__)

MIN_BONE_M = 1e-3          # shorter offsets are zero-length bones
MIN_HEIGHT_M, MAX_HEIGHT_M = 1.0, 2.5


class ModelBuildError(ValueError):
    """A skeleton (or reference motion) that cannot make a sensible humanoid, with the reason."""


# --------------------------------------------------------------------------------------------
# Joint mapping


@dataclass
class BodyPlan:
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


def map_joints(skeleton: Skeleton) -> BodyPlan:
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
    return BodyPlan(sk, root, carriers, classes, sides, body_joints, merged)


_EXAMPLES = {"thigh": "UpperLeg_L / LeftUpLeg", "shank": "LowerLeg_L / LeftLeg",
             "foot": "Foot_L / LeftFoot"}


# --------------------------------------------------------------------------------------------
# Mean pose


def _rest_motion(sk: Skeleton) -> Motion:
    rot = np.zeros((1, sk.num_joints, 4))
    rot[..., 3] = 1.0
    return Motion(sk, rot, sk.offsets[None].copy(), 30.0, "rest pose")


def _heading_canonicaliser(plan: BodyPlan, pos: np.ndarray) -> Rotation:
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


def set_mean_pose(plan: BodyPlan, reference: Motion | None) -> None:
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
class Geom:
    kind: str                 # "capsule" | "box" | "sphere"
    a: np.ndarray = None      # capsule ends (body frame, metres)
    b: np.ndarray = None
    radius: float = 0.0
    center: np.ndarray = None # box centre, half sizes, yaw (body frame)
    half: np.ndarray = None
    yaw: float = 0.0


@dataclass
class BodyShape:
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


def _main_child(plan: BodyPlan, k: int) -> int | None:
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


def _end_site(plan: BodyPlan, k: int) -> np.ndarray | None:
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


def _stature_estimate(plan: BodyPlan) -> float:
    """Stature from the hip joints' height (Drillis & Contini), to size parts the skeleton lacks."""
    thighs = [k for k in plan.body_joints if plan.classes[k] == "thigh"]
    feet = [k for k in plan.body_joints if plan.classes[k] == "foot"]
    hip = np.mean([plan.world_pos[k, 2] for k in thighs])
    sole = min(plan.world_pos[k, 2] - plan.ankle_height[k] for k in feet)
    return float((hip - sole) / anth.HIP_JOINT_HEIGHT)


def body_shapes(plan: BodyPlan, config: HumanoidConfig) -> tuple[dict[int, BodyShape], float]:
    sk = plan.skeleton
    P = plan.world_pos
    H = _stature_estimate(plan)
    if not MIN_HEIGHT_M <= H <= MAX_HEIGHT_M:
        raise ModelBuildError(scale_message(H, sk.scale))
    for k, h in list(plan.ankle_height.items()) + list(plan.toe_height.items()):
        if not 0.0 < h < 0.15 * H:
            raise ModelBuildError(
                f"{sk.names[k]} stands {h:.3f} m above y = 0 when planted; the builder expects "
                "the reference's floor at y = 0 (pass a reference motion that walks on it)")
    shapes: dict[int, BodyShape] = {}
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
        shapes[k] = BodyShape(k, cls, 0.0, proximal, distal)

    _feet_shapes(plan, shapes, H, config)
    for k, s in shapes.items():
        if s.segment not in ("foot", "toes"):
            s.length = float(np.linalg.norm(s.distal - s.proximal))
    return shapes, H


_FALLBACK_ROWS = ("hand", "upper_arm", "forearm", "thigh", "shank")


def scale_message(height: float, scale: float) -> str:
    msg = (f"the skeleton stands about {height:.2f} m tall, far from a human's "
           f"{MIN_HEIGHT_M}-{MAX_HEIGHT_M} m (read with scale={scale} m per file unit)")
    for unit, s in (("inches", 0.0254), ("millimetres", 0.001), ("centimetres", 0.01),
                    ("metres", 1.0)):
        fixed = height / scale * s
        if abs(s - scale) > 1e-9 and MIN_HEIGHT_M <= fixed <= MAX_HEIGHT_M:
            msg += f"; if the file is in {unit}, read it with scale={s} ({fixed:.2f} m)"
            break
    return msg


def _feet_shapes(plan: BodyPlan, shapes: dict, H: float, config: HumanoidConfig) -> None:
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
        s.geoms = [Geom("box", center=center, half=np.array([(front - back) / 2, width / 2,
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
        t.geoms = [Geom("box", center=tcenter, half=np.array([toe_len / 2, width / 2,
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


def set_masses(plan: BodyPlan, shapes: dict[int, BodyShape], config: HumanoidConfig) -> None:
    sex, M = config.sex, config.body_mass
    table = anth.DE_LEVA[sex]
    by = {}
    for k, s in shapes.items():
        by.setdefault(s.segment, []).append(k)

    def chain_order(ks):  # bottom to top: by depth in the hierarchy
        return sorted(ks, key=plan.skeleton.depth)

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


def add_capsules(plan: BodyPlan, shapes: dict[int, BodyShape], config: HumanoidConfig) -> None:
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
        s.geoms = [Geom("capsule", a=a + r * u, b=b - r * u, radius=r)]
