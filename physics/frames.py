"""The one place where the library's Y-up world meets MuJoCo's Z-up world.

The library (walknet.bvh) works in metres with the file's Y up; MuJoCo's world has Z up and
gravity along -Z. A world vector v maps to ``UP_TO_Z.apply(v)`` (a +90 degree turn about X:
y -> z, z -> -y) and a world orientation R to ``UP_TO_Z * R``; body-local quantities (offsets,
local rotations) keep their values, since each body frame is its BVH joint's frame turned by the
fixed rotation :class:`~physics.mjcf.BodySpec` stores.

Quaternions: the library uses scipy's (x, y, z, w), MuJoCo (w, x, y, z); :func:`to_wxyz` and
:func:`to_xyzw` convert, nowhere else does.

Pose <-> qpos: a humanoid's qpos is the root's free joint (position, then orientation as w x y z)
followed by three hinge angles per body (intrinsic Euler angles in the body's ``order``, relative
to its mean-pose rotation). :func:`motion_to_qpos` and :func:`qpos_to_pose` convert, exact
inverses on the joints that have bodies. They run every frame of a simulation, so the constant
rotations are folded together once per layout and the products are numpy Hamilton products
(:func:`quat_mul`) over all bodies at once; scipy does the Euler angles.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from walknet.bvh import Pose, forward_kinematics

if TYPE_CHECKING:  # pragma: no cover
    from physics.mjcf import HumanoidLayout

UP_TO_Z = Rotation.from_euler("x", 90, degrees=True)
Z_TO_UP = UP_TO_Z.inv()


def to_wxyz(q: np.ndarray) -> np.ndarray:
    """(..., 4) scipy (x, y, z, w) quaternions to MuJoCo's (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def to_xyzw(q: np.ndarray) -> np.ndarray:
    """(..., 4) MuJoCo (w, x, y, z) quaternions to scipy's (x, y, z, w)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def vec_to_mj(v: np.ndarray) -> np.ndarray:
    """(..., 3) library (Y up) world vectors to MuJoCo (Z up): (x, y, z) -> (x, -z, y)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)


def vec_from_mj(v: np.ndarray) -> np.ndarray:
    """(..., 3) MuJoCo (Z up) world vectors to the library's (Y up): (x, y, z) -> (x, z, -y)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)


def rot_to_mj(r: Rotation) -> Rotation:
    """A world orientation in the library's frame to MuJoCo's."""
    return UP_TO_Z * r


def rot_from_mj(r: Rotation) -> Rotation:
    """A world orientation in MuJoCo's frame to the library's."""
    return Z_TO_UP * r


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) scipy-order (x, y, z, w) quaternions (broadcasting);
    the rotation ``a * b`` applies b first, as scipy's ``Rotation`` product does."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    # Component by component, out_i = aw b_i + ax (+-b) + ay (+-b) + az (+-b) with b's
    # components permuted: four products of whole (..., 4) arrays instead of sixteen of their
    # columns (this runs on single frames of a live stream, where each numpy call's overhead
    # is the cost), summed in the order the written-out formula sums them.
    out = a[..., 3:] * b
    for i, (perm, sign) in enumerate(_HAMILTON):
        out += a[..., i:i + 1] * (b[..., perm] * sign)
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    """(..., 4) inverse of unit quaternions (x, y, z, w)."""
    return np.asarray(q, dtype=float) * _CONJ


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    # u x v over whole arrays with permuted components (as quat_mul, for single frames).
    return u[..., _YZX] * v[..., _ZXY] - u[..., _ZXY] * v[..., _YZX]


_YZX, _ZXY = np.array([1, 2, 0]), np.array([2, 0, 1])


def quat_apply(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) vectors v turned by unit quaternions q (..., 4), x y z w."""
    q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


_CONJ = np.array([-1.0, -1.0, -1.0, 1.0])
# Per component of a (x, y, z), the permutation of b's components it multiplies and their signs.
_HAMILTON = ((np.array([3, 2, 1, 0]), np.array([1.0, -1.0, 1.0, -1.0])),
             (np.array([2, 3, 0, 1]), np.array([1.0, 1.0, -1.0, -1.0])),
             (np.array([1, 0, 3, 2]), np.array([-1.0, 1.0, 1.0, -1.0])))
_UP_TO_Z_Q = UP_TO_Z.as_quat()
_IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def body_root_world(layout: "HumanoidLayout", rotations: np.ndarray, translations: np.ndarray):
    """World position (T, 3) and orientation (T, 4 xyzw) of the body root, library frame.

    rotations (T, J, 4), translations (T, J, 3): local, as in a Motion. The carriers above the
    body root (Bandai's joint_Root) are composed in.
    """
    tab = _table(layout)
    T = rotations.shape[0]
    pos = np.zeros((T, 3))
    rot = _IDENTITY           # broadcast over the frames by the first product
    for j in tab.chain:
        pos = pos + quat_apply(rot, translations[:, j])
        rot = quat_mul(rot, rotations[:, j])
    return pos, rot


def motion_to_qpos(layout: "HumanoidLayout", rotations: np.ndarray,
                   translations: np.ndarray, height_offset: float = 0.0,
                   unwrap: bool = True) -> np.ndarray:
    """(T, nq) humanoid qpos from local joint rotations (T, J, 4) and translations (T, J, 3).

    height_offset: metres added to the root's height (the tracker's floor placement). With
    ``unwrap`` hinge angles are unwrapped over time so a twist through +-pi does not jump;
    without, every frame is converted as :func:`pose_to_qpos` converts it alone.
    """
    rotations = np.asarray(rotations, dtype=float)
    translations = np.asarray(translations, dtype=float)
    if rotations.ndim != 3 or rotations.shape[1:] != (layout.skeleton.num_joints, 4):
        raise ValueError(f"rotations must be (T, {layout.skeleton.num_joints}, 4), "
                         f"got {rotations.shape}")
    tab = _table(layout)
    T = rotations.shape[0]
    qpos = np.empty((T, layout.nq))
    pos, rot = body_root_world(layout, rotations, translations)
    qpos[:, :3] = vec_to_mj(pos)
    qpos[:, 2] += height_offset
    qpos[:, 3:7] = to_wxyz(quat_mul(quat_mul(_UP_TO_Z_Q, rot), tab.root_frame))
    # Hinge rotation = frame^-1 rest^-1 local frame, for all frames and bodies at once.
    rel = quat_mul(quat_mul(tab.pre, rotations[:, tab.joints]), tab.post)
    for order, ks, _ in tab.groups:
        angles = Rotation.from_quat(rel[:, ks].reshape(-1, 4)).as_euler(order).reshape(
            T, len(ks), 3)
        if unwrap and T > 1:
            angles = np.unwrap(angles, axis=0)
        qpos[:, (7 + 3 * ks[:, None] + np.arange(3)).ravel()] = angles.reshape(T, -1)
    return qpos


def pose_to_qpos(layout: "HumanoidLayout", pose: Pose, height_offset: float = 0.0) -> np.ndarray:
    """(nq,) qpos of one :class:`Pose`."""
    return motion_to_qpos(layout, pose.rotations[None], pose.translations[None], height_offset)[0]


def qpos_to_pose(layout: "HumanoidLayout", qpos: np.ndarray, template: Pose,
                 height_offset: float = 0.0) -> Pose:
    """The :class:`Pose` a humanoid qpos (nq,) stands for.

    template: a pose on the same skeleton giving what the model does not simulate (the local
    rotations of merged joints such as fingers, the carriers above the body root, every
    translation but the root's). ``height_offset`` is subtracted from the root height.
    """
    rotations, translations = qpos_to_motion(layout, np.asarray(qpos, dtype=float)[None],
                                             template.rotations[None],
                                             template.translations[None], height_offset)
    return Pose(layout.skeleton, rotations[0], translations[0])


def qpos_to_motion(layout: "HumanoidLayout", qpos: np.ndarray, rotations: np.ndarray,
                   translations: np.ndarray, height_offset: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (T, J, 4) and translations (T, J, 3) of humanoid qpos frames (T, nq):
    :func:`qpos_to_pose` for many frames at once, the template frames given as arrays (T, J, 4)
    and (T, J, 3) (a tracker converts a whole run in one call)."""
    tab = _table(layout)
    qpos = np.asarray(qpos, dtype=float)
    rotations = np.array(rotations, dtype=float)
    translations = np.array(translations, dtype=float)
    T = qpos.shape[0]
    world = quat_mul(quat_mul(quat_conj(_UP_TO_Z_Q), to_xyzw(qpos[:, 3:7])),
                     quat_conj(tab.root_frame))
    p = qpos[:, :3].copy()
    p[:, 2] -= height_offset
    p_world = vec_from_mj(p)
    # The body root's local pose is relative to the carriers above it, taken from the template.
    c_pos, c_rot = np.zeros((T, 3)), np.tile(_IDENTITY, (T, 1))
    for j in tab.chain[:-1]:
        c_pos = c_pos + quat_apply(c_rot, translations[:, j])
        c_rot = quat_mul(c_rot, rotations[:, j])
    rotations[:, tab.root] = quat_mul(quat_conj(c_rot), world)
    translations[:, tab.root] = quat_apply(quat_conj(c_rot), p_world - c_pos)
    angles = qpos[:, 7:].reshape(T, -1, 3)
    hinge = np.empty((T, len(tab.joints), 4))
    for order, ks, _ in tab.groups:
        hinge[:, ks] = Rotation.from_euler(order, angles[:, ks].reshape(-1, 3)).as_quat().reshape(
            T, len(ks), 4)
    rotations[:, tab.joints] = quat_mul(quat_mul(tab.rest_frame, hinge), tab.frame_inv)
    return rotations, translations


def world_joint_positions_mj(pose: Pose) -> np.ndarray:
    """(J, 3) world joint positions of a pose in MuJoCo's frame (to compare with sites)."""
    pos, _ = forward_kinematics(pose.skeleton, pose.rotations[None], pose.translations[None])
    return vec_to_mj(pos[0])


class _Table:
    """A layout's constant rotations folded for :func:`motion_to_qpos` / :func:`qpos_to_pose`.

    For each non-root body (index k into layout.bodies[1:]): pre = frame^-1 rest^-1, post = frame,
    rest_frame = rest frame, frame_inv = frame^-1. groups: (Euler order, body indices, their
    skeleton joints). chain: skeleton indices of the carriers then the body root.
    """

    def __init__(self, layout: "HumanoidLayout"):
        sk = layout.skeleton
        bodies = layout.bodies[1:]
        rest = np.array([b.rest for b in bodies], float).reshape(-1, 4)
        frame = np.array([b.frame for b in bodies], float).reshape(-1, 4)
        self.pre = quat_mul(quat_conj(frame), quat_conj(rest))
        self.post = frame
        self.rest_frame = quat_mul(rest, frame)
        self.frame_inv = quat_conj(frame)
        self.root_frame = np.asarray(layout.bodies[0].frame, float)
        self.root = sk.index(layout.root)
        self.chain = [sk.index(c) for c in layout.carriers] + [self.root]
        self.joints = np.array([sk.index(b.joint) for b in bodies])   # per body, its joint
        self.groups = []
        for order in sorted({b.order for b in bodies}):
            ks = np.array([k for k, b in enumerate(bodies) if b.order == order])
            self.groups.append((order, ks, np.array([sk.index(bodies[k].joint) for k in ks])))


def _table(layout: "HumanoidLayout") -> _Table:
    tab = layout.__dict__.get("_frames_table")
    if tab is None:
        tab = _Table(layout)
        layout.__dict__["_frames_table"] = tab
    return tab
