"""Motion to per-frame feature vectors and back.

A raw frame (``motion_to_raw``) holds, in this column order:

* ``root.vel_x``, ``root.vel_z``: the body root's floor velocity (m/s) over the step from the
  previous frame, expressed in the root's heading frame at this frame (+z forward, +x the
  subject's left);
* ``root.height``: the root's height above the floor (m);
* ``root.yaw_rate``: heading change from the previous frame (rad/s, right-hand rule about the up
  axis, so positive = turning left);
* ``root.rot_x/y/z``: the root's world orientation with the heading removed, an exponential map;
* ``<joint>.rot_x/y/z`` for every other body joint with rotation channels: its local rotation as
  an exponential map that is continuous over the take;
* ``<joint>.pos_x/y/z`` for every other body joint with position channels: its local translation
  (m). (Bandai repeats the offsets there; ``FeatureSpec`` drops such constant columns.)

Frame 0 has no previous frame: its velocity and yaw rate repeat frame 1's, and the take's start
``RootState`` (floor position and heading at frame 0) anchors the integration instead.

Heading. The heading is the yaw of the horizontal perpendicular to the left-to-right hip line,
``up x (R_root @ (o_right - o_left))``, where ``o_left``, ``o_right`` are the root-local offsets
of the left and right hip joints, children of the root found by name (``UpperLeg_L``,
``LeftUpLeg``, ...). Both corpora's legs hang from the body root; this needs neither the root's
local axes to mean anything (Bandai's Hips axes are turned ~90 degrees about Z, so a twist about a
root-local axis is wrong there) nor an upright rest pose, and it ignores forward lean. It is
degenerate only when the hip line is vertical, which walking never does; on the corpus the
heading-frame velocity is forwards (positive ``root.vel_z``) for walks and runs.

Carriers. Joints above the body root (Bandai's ``joint_Root``) are folded into the root's world
pose: ``raw_to_motion`` writes them as identity rotations at zero translation (their offset where
they have no position channels) and puts the root's whole world pose into its own channels, so
every body joint's world position matches while the carrier's own position does not.

Only Y-up skeletons are supported (both corpora); the floor plane is the file's X-Z plane.
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from walknet.bvh import Motion, Pose, Skeleton, format_bvh, forward_kinematics, read_bvh

log = logging.getLogger(__name__)

UP = np.array([0.0, 1.0, 0.0])
ROOT_COLUMNS = ["root.vel_x", "root.vel_z", "root.height", "root.yaw_rate",
                "root.rot_x", "root.rot_y", "root.rot_z"]
_N_ROOT = len(ROOT_COLUMNS)
_LEGGY = ("leg", "hip", "thigh")


@dataclass(frozen=True)
class RootState:
    """The body root's floor-plane position (metres, the file's X and Z) and heading (radians
    about the up axis, 0 = facing +Z)."""

    x: float
    z: float
    yaw: float

    def to_dict(self) -> dict:
        return {"x": float(self.x), "z": float(self.z), "yaw": float(self.yaw)}

    @classmethod
    def from_dict(cls, d: dict) -> "RootState":
        return cls(float(d["x"]), float(d["z"]), float(d["yaw"]))


# --------------------------------------------------------------------------------------------
# Pure helpers


def yaw_rotation(yaw: np.ndarray) -> Rotation:
    """Rotations about the up axis by ``yaw`` (T,) radians."""
    return Rotation.from_rotvec(np.asarray(yaw, dtype=float).reshape(-1, 1) * UP)


def _yaw_times(yaw: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(T, 4) quaternions (x, y, z, w) of ``yaw_rotation(yaw) * q`` for q (T, 4), written out."""
    s, c = np.sin(0.5 * yaw), np.cos(0.5 * yaw)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([c * x + s * z, c * y + s * w, c * z - s * x, c * w - s * y], axis=-1)


def _turn_floor_vector(xz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T, 2) floor-plane vectors (x, z) turned by ``yaw`` about the up axis, as
    ``yaw_rotation(yaw).apply`` turns (x, 0, z)."""
    s, c = np.sin(yaw), np.cos(yaw)
    return np.stack([c * xz[:, 0] + s * xz[:, 1], c * xz[:, 1] - s * xz[:, 0]], axis=-1)


def heading_from_hips(lr_world: np.ndarray) -> np.ndarray:
    """(T,) heading yaw of ``up x lr`` for (T, 3) left-to-right hip vectors in world coordinates.

    ``up x (a, b, c) = (c, 0, -a)``, and a yaw of y turns +Z into (sin y, 0, cos y).
    """
    return np.arctan2(lr_world[:, 2], -lr_world[:, 0])


def rotation_groups(columns: Sequence[str]) -> np.ndarray:
    """(G,) the index of each rotation triple's ``rot_x`` column in a raw layout."""
    return np.array([i for i, c in enumerate(columns) if c.endswith(".rot_x")], dtype=int)


def compose_rotations(raw: np.ndarray, groups: np.ndarray, reference: np.ndarray,
                      inverse: bool) -> np.ndarray:
    """Raw frames (..., D_raw) with each rotation triple g (exponential map of R) replaced by
    that of ``reference[g]^-1 R`` (inverse) or ``reference[g] R``; other columns unchanged. The
    result is scipy's exponential map (norm at most pi).

    groups: (G,) first column of each triple; reference: (G, 4) quaternions (x, y, z, w).
    Written out in numpy rather than with scipy's Rotation because a generator decodes every
    agent's frame with it: for a thousand agents about 1 ms against scipy's 33, the same numbers
    to 1e-9 (a test checks them against scipy).
    """
    ref = np.asarray(reference, dtype=float)
    if inverse:
        ref = ref * np.array([-1.0, -1.0, -1.0, 1.0])
    return _compose(raw, _triple_columns(groups), _left_product_matrices(ref))


def _triple_columns(groups: np.ndarray) -> np.ndarray:
    return (np.asarray(groups, dtype=int)[:, None] + np.arange(3)[None]).reshape(-1)


def _compose(raw: np.ndarray, cols: np.ndarray, left: np.ndarray) -> np.ndarray:
    """compose_rotations with the triples' columns and the reference's product matrices given."""
    raw = np.asarray(raw, dtype=float)
    out = raw.copy()
    if len(cols) == 0 or raw.size == 0:
        return out
    v = raw[..., cols].reshape(raw.shape[:-1] + (len(cols) // 3, 3))
    q = np.einsum("gij,...gj->...gi", left, _quat_from_rotvec(v))
    out[..., cols] = _rotvec_from_quat(q).reshape(raw.shape[:-1] + (len(cols),))
    return out


def _quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) of exponential maps (..., 3)."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    # sin(angle / 2) / angle = sinc(angle / 2 pi) / 2, exact at 0 (numpy's sinc is sin(pi x) / pi x).
    return np.concatenate([v * (0.5 * np.sinc(angle / (2 * np.pi))), np.cos(0.5 * angle)], axis=-1)


def _rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """(..., 3) exponential maps with norm in [0, pi] of unit quaternions (..., 4)."""
    q = np.where(q[..., 3:] < 0, -q, q)
    xyz = q[..., :3]
    angle = 2.0 * np.arctan2(np.linalg.norm(xyz, axis=-1, keepdims=True), q[..., 3:])
    # angle / sin(angle / 2) = 2 / sinc(angle / 2 pi); the angle is at most pi, so sinc >= 2 / pi.
    return xyz * (2.0 / np.sinc(angle / (2 * np.pi)))


def _left_product_matrices(a: np.ndarray) -> np.ndarray:
    """(G, 4, 4) matrices L with L[g] @ b = a[g] b (Hamilton product, quaternions (x, y, z, w)):
    composing with a fixed rotation is linear in the other quaternion."""
    x, y, z, w = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    return np.stack([np.stack([w, -z, y, x], -1), np.stack([z, w, -x, y], -1),
                     np.stack([-y, x, w, z], -1), np.stack([-x, -y, -z, w], -1)], axis=1)


def continuous_expmap(quats: np.ndarray) -> np.ndarray:
    """Exponential maps (T, N, 3) of unit quaternions (T, N, 4) without 2*pi flips over time.

    scipy's rotation vectors have norms in [0, pi] and jump to the opposite side when a rotation
    passes through pi. Each frame picks, per rotation, whichever of ``v`` and the equivalent
    ``v - 2 pi v / |v|`` is nearer the previous frame's choice, so the path stays continuous as
    long as it stays below 2 pi.
    """
    T, N = quats.shape[:2]
    v = Rotation.from_quat(quats.reshape(-1, 4)).as_rotvec().reshape(T, N, 3)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    alt = v - 2 * np.pi * v / np.maximum(norm, 1e-12)
    # Rotations far from pi never need the other branch unless the previous frame took it.
    out = v.copy()
    for t in range(1, T):
        prev = out[t - 1]
        use_alt = (np.sum((alt[t] - prev) ** 2, -1) < np.sum((v[t] - prev) ** 2, -1))
        use_alt &= norm[t, :, 0] > 1e-9
        out[t] = np.where(use_alt[:, None], alt[t], v[t])
    return out


def _side(name: str) -> str | None:
    """'L' or 'R' for a left or right joint name (UpperLeg_L, LeftUpLeg, LHip, leg.l), else None."""
    marks = {"L": r"(^(Left|left|L(?=[A-Z_.\-]))|[_.\-](L|l|Left|left)$|Left)",
             "R": r"(^(Right|right|R(?=[A-Z_.\-]))|[_.\-](R|r|Right|right)$|Right)"}
    found = [s for s, pat in marks.items() if re.search(pat, name)]
    return found[0] if len(found) == 1 else None


def hip_joints(skeleton: Skeleton) -> tuple[int, int]:
    """(left, right) hip joints: the body root's children named for a side (legs preferred)."""
    root = skeleton.root_index()
    kids = skeleton.children(root)
    pick = {}
    for s in "LR":
        cands = [k for k in kids if _side(skeleton.names[k]) == s]
        if len(cands) > 1:
            cands = [k for k in cands if any(w in skeleton.names[k].lower() for w in _LEGGY)]
        if len(cands) != 1:
            raise ValueError(
                f"cannot find the {'left' if s == 'L' else 'right'} hip among the children of the "
                f"body root {skeleton.names[root]!r} ({[skeleton.names[k] for k in kids]}): the "
                "heading needs one left and one right leg joint named like UpperLeg_L/LeftUpLeg")
        pick[s] = cands[0]
    return pick["L"], pick["R"]


# --------------------------------------------------------------------------------------------
# Column layout


@dataclass(frozen=True)
class _Layout:
    """Which joints fill which raw columns, derived from the skeleton alone."""

    root: int
    carriers: tuple[int, ...]
    rot_joints: tuple[int, ...]
    pos_joints: tuple[int, ...]
    lr_local: np.ndarray  # (3,) right hip minus left hip, root-local

    @classmethod
    def of(cls, skeleton: Skeleton) -> "_Layout":
        if skeleton.up_axis != "y":
            raise ValueError("features support Y-up skeletons only, got "
                             f"up_axis={skeleton.up_axis!r}")
        tops = np.flatnonzero(skeleton.parents < 0)
        if len(tops) != 1:
            raise ValueError(f"features need a skeleton with one ROOT, got {len(tops)}: "
                             f"{[skeleton.names[j] for j in tops]}")
        root = skeleton.root_index()
        carriers = []
        p = int(skeleton.parents[root])
        while p >= 0:
            carriers.insert(0, p)
            p = int(skeleton.parents[p])
        body = [j for j in range(skeleton.num_joints) if j != root and j not in carriers]
        left, right = hip_joints(skeleton)
        lr = skeleton.offsets[right] - skeleton.offsets[left]
        if np.linalg.norm(lr) < 1e-6:
            raise ValueError(f"the hips {skeleton.names[left]!r} and {skeleton.names[right]!r} "
                             "have the same offset: the heading needs them apart")
        return cls(root, tuple(carriers),
                   tuple(j for j in body if skeleton.has_rotation(j)),
                   tuple(j for j in body if skeleton.has_position(j)), lr)

    def columns(self, skeleton: Skeleton) -> list[str]:
        cols = list(ROOT_COLUMNS)
        for j in self.rot_joints:
            cols += [f"{skeleton.names[j]}.rot_{a}" for a in "xyz"]
        for j in self.pos_joints:
            cols += [f"{skeleton.names[j]}.pos_{a}" for a in "xyz"]
        return cols

    @property
    def width(self) -> int:
        return _N_ROOT + 3 * len(self.rot_joints) + 3 * len(self.pos_joints)


def raw_columns(skeleton: Skeleton) -> list[str]:
    """The raw column names ``motion_to_raw`` produces for ``skeleton``."""
    return _Layout.of(skeleton).columns(skeleton)


# --------------------------------------------------------------------------------------------
# Forward: motion to raw


def _root_world(motion: Motion, layout: _Layout):
    """World position (T, 3) and rotation of the body root, carriers included."""
    pos, rot = forward_kinematics(motion.skeleton, motion.rotations, motion.translations)
    return pos[:, layout.root], Rotation.from_quat(rot[:, layout.root])


def _heading(root_rot: Rotation, layout: _Layout) -> np.ndarray:
    yaw = heading_from_hips(root_rot.apply(layout.lr_local))
    return np.unwrap(yaw)


def root_trajectory(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """The body root's floor path (T, 2) as (x, z) metres and heading (T,) radians, unwrapped,
    at the motion's own frame rate."""
    layout = _Layout.of(motion.skeleton)
    pos, rot = _root_world(motion, layout)
    return pos[:, [0, 2]].copy(), _heading(rot, layout)


def _check_motion(motion: Motion) -> None:
    if motion.num_frames < 1:
        raise ValueError("the motion has no frames")
    if not (np.all(np.isfinite(motion.rotations)) and np.all(np.isfinite(motion.translations))):
        raise ValueError(f"the motion {motion.source or ''} has NaN or infinite values")
    if not motion.fps > 0:
        raise ValueError(f"the motion's frame rate must be positive, got {motion.fps}")


def motion_to_raw(motion: Motion, fps: float = 30.0) -> tuple[np.ndarray, RootState, list[str]]:
    """Raw features (T, D_raw) of ``motion`` resampled to ``fps``, its start state and the
    column names (see the module docstring for the layout)."""
    _check_motion(motion)
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    layout = _Layout.of(motion.skeleton)
    m = motion.resample(fps)
    T = m.num_frames
    pos, rot = _root_world(m, layout)
    yaw = _heading(rot, layout)
    raw = np.empty((T, layout.width))
    if T > 1:
        step = np.diff(pos, axis=0) * np.array([1.0, 0.0, 1.0])
        local = yaw_rotation(yaw[1:]).inv().apply(step) * fps
        raw[1:, 0], raw[1:, 1] = local[:, 0], local[:, 2]
        raw[1:, 3] = np.diff(yaw) * fps
        raw[0, [0, 1, 3]] = raw[1, [0, 1, 3]]
    else:
        raw[0, [0, 1, 3]] = 0.0
    raw[:, 2] = pos[:, 1]
    levelled = (yaw_rotation(yaw).inv() * rot).as_quat()
    quats = np.concatenate([levelled[:, None], m.rotations[:, list(layout.rot_joints)]], axis=1)
    raw[:, 4:4 + 3 * quats.shape[1]] = continuous_expmap(quats).reshape(T, -1)
    if layout.pos_joints:
        raw[:, _N_ROOT + 3 * len(layout.rot_joints):] = (
            m.translations[:, list(layout.pos_joints)].reshape(T, -1))
    start = RootState(float(pos[0, 0]), float(pos[0, 2]), float(yaw[0]))
    return raw, start, layout.columns(m.skeleton)


# --------------------------------------------------------------------------------------------
# Inverse: raw to motion


def _integrate(raw: np.ndarray, start: RootState, fps: float, first_moves: bool):
    """Floor path (T, 2) and heading (T,) from raw velocities and yaw rates.

    Frame t's heading is the previous one plus its yaw rate / fps, and its position the previous
    one plus its velocity turned by its own heading, / fps (the exact inverse of the forward
    differences). Frame 0 sits at ``start`` unless ``first_moves``.
    """
    T = raw.shape[0]
    dyaw = raw[:, 3] / fps
    if not first_moves:
        dyaw = np.concatenate([[0.0], dyaw[1:]])
    yaw = start.yaw + np.cumsum(dyaw)
    vel = np.stack([raw[:, 0], np.zeros(T), raw[:, 1]], -1) / fps
    step = yaw_rotation(yaw).apply(vel)
    if not first_moves:
        step[0] = 0.0
    xz = np.array([start.x, start.z]) + np.cumsum(step[:, [0, 2]], axis=0)
    return xz, yaw


def _local_pose(raw: np.ndarray, xz: np.ndarray, yaw: np.ndarray, skeleton: Skeleton,
                layout: _Layout):
    """Local rotations (T, J, 4) and translations (T, J, 3) from raw frames and the root path."""
    T = raw.shape[0]
    J = skeleton.num_joints
    rotations = np.zeros((T, J, 4))
    rotations[..., 3] = 1.0
    translations = np.broadcast_to(skeleton.offsets, (T, J, 3)).copy()
    carrier_pos = np.zeros(3)
    for c in layout.carriers:
        if skeleton.has_position(c):
            translations[:, c] = 0.0
        carrier_pos = carrier_pos + translations[0, c]
    n_rot = len(layout.rot_joints)
    # numpy rather than scipy's Rotation: a generator decodes every frame here, and for one agent
    # scipy's per-call overhead was most of the decoding time (same numbers; a test checks).
    quats = _quat_from_rotvec(raw[:, 4:4 + 3 * (n_rot + 1)].reshape(T, n_rot + 1, 3))
    rotations[:, layout.root] = _yaw_times(yaw, quats[:, 0])
    rotations[:, list(layout.rot_joints)] = quats[:, 1:]
    root_pos = np.stack([xz[:, 0], raw[:, 2], xz[:, 1]], -1)
    translations[:, layout.root] = root_pos - carrier_pos
    if layout.pos_joints:
        translations[:, list(layout.pos_joints)] = (
            raw[:, _N_ROOT + 3 * n_rot:].reshape(T, len(layout.pos_joints), 3))
    return rotations, translations


def _check_raw(raw: np.ndarray, layout: _Layout, skeleton: Skeleton) -> np.ndarray:
    raw = np.asarray(raw, dtype=float)
    if raw.ndim != 2 or raw.shape[1] != layout.width:
        raise ValueError(f"raw features for skeleton {skeleton.fingerprint()} must have "
                         f"{layout.width} columns, (T, {layout.width}), got shape {raw.shape}")
    if not np.all(np.isfinite(raw)):
        bad = np.argwhere(~np.isfinite(raw))[0]
        raise ValueError(f"raw features have NaN or infinite values (first at frame {bad[0]}, "
                         f"column {bad[1]})")
    return raw


def raw_to_motion(raw: np.ndarray, skeleton: Skeleton, start: RootState, fps: float) -> Motion:
    """The exact inverse of :func:`motion_to_raw`: a Motion at ``fps`` whose body-joint world
    positions match the (resampled) original, the root path integrated from ``start``.
    Carrier joints above the body root come back as identity (see the module docstring)."""
    layout = _Layout.of(skeleton)
    raw = _check_raw(raw, layout, skeleton)
    if raw.shape[0] < 1:
        raise ValueError("raw features have no frames")
    xz, yaw = _integrate(raw, start, fps, first_moves=False)
    rotations, translations = _local_pose(raw, xz, yaw, skeleton, layout)
    return Motion(skeleton, rotations, translations, float(fps), "features")


class BatchPoseDecoder:
    """Raw frames of many agents to Poses, one frame per agent per ``step``, integrating each
    agent's root (for the generator; one vectorised pass instead of one per agent).

    ``starts`` are the root states of each agent's first stepped frame: the first ``step`` places
    an agent's frame there, each later one moves it by that frame's velocity and yaw rate, as in
    :func:`raw_to_motion`. ``first=False``: the starts are the states of frames already stepped
    (a walk that continues), so the first ``step`` moves too. ``lock``: a
    :class:`walknet.footlock.FootLock` for these agents that shifts each root to keep its planted
    foot in place (None: the path is the velocities' integral, exactly).
    """

    def __init__(self, spec: "FeatureSpec", starts: Sequence[RootState], first: bool = True,
                 lock=None):
        self.skeleton = spec.skeleton
        self.fps = float(spec.fps)
        self._layout = _Layout.of(self.skeleton)
        if list(spec.columns) != self._layout.columns(self.skeleton):
            raise ValueError("the feature spec's columns do not match its skeleton's raw layout")
        if len(starts) < 1:
            raise ValueError("a BatchPoseDecoder needs at least one agent")
        self._xz = np.array([[s.x, s.z] for s in starts], dtype=float)
        self._yaw = np.array([s.yaw for s in starts], dtype=float)
        self._first = np.full(len(starts), bool(first))
        self.lock = lock

    @property
    def num_agents(self) -> int:
        return len(self._yaw)

    @property
    def states(self) -> list[RootState]:
        return [RootState(float(x), float(z), float(y))
                for (x, z), y in zip(self._xz, self._yaw)]

    def set_state(self, i: int, state: RootState, first: bool = False) -> None:
        """Place agent ``i`` at ``state``; ``first``: its next frame sits there without moving."""
        self._xz[i] = (state.x, state.z)
        self._yaw[i] = state.yaw
        self._first[i] = first
        if self.lock is not None:
            self.lock.forget(i)

    def step_arrays(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations (A, J, 4) and translations (A, J, 3) of raw frames (A, D_raw)."""
        raw = _check_raw(raw, self._layout, self.skeleton)
        if raw.shape[0] != self.num_agents:
            raise ValueError(f"expected one raw frame per agent ({self.num_agents}), "
                             f"got {raw.shape[0]}")
        moves = ~self._first
        self._yaw = self._yaw + np.where(moves, raw[:, 3] / self.fps, 0.0)
        step = _turn_floor_vector(raw[:, :2] / self.fps, self._yaw)
        self._xz = self._xz + np.where(moves[:, None], step, 0.0)
        self._first[:] = False
        rotations, translations = _local_pose(raw, self._xz, self._yaw, self.skeleton,
                                              self._layout)
        if self.lock is not None:
            shift = self.lock.shift(rotations, translations)
            self._xz = self._xz + shift
            translations[:, self._layout.root, 0] += shift[:, 0]
            translations[:, self._layout.root, 2] += shift[:, 1]
        return rotations, translations

    def step(self, raw: np.ndarray) -> list[Pose]:
        """One Pose per agent from raw frames (A, D_raw)."""
        rotations, translations = self.step_arrays(raw)
        return [Pose(self.skeleton, r, t) for r, t in zip(rotations, translations)]


class PoseDecoder:
    """Raw frames to Poses one at a time for one agent (a :class:`BatchPoseDecoder` of one).

    Stepping a take's raw frames from its start state reproduces ``raw_to_motion`` exactly.
    """

    def __init__(self, spec: "FeatureSpec", start: RootState):
        self._batch = BatchPoseDecoder(spec, [start])
        self.skeleton = self._batch.skeleton
        self.fps = self._batch.fps

    @property
    def state(self) -> RootState:
        return self._batch.states[0]

    def step(self, raw_frame: np.ndarray) -> Pose:
        """The Pose of one raw frame (D_raw,); advances ``state``."""
        return self._batch.step(np.asarray(raw_frame, dtype=float).reshape(1, -1))[0]


# --------------------------------------------------------------------------------------------
# Normalisation


# A column that spreads less than this over the takes (metres, radians) shows no motion, and
# normalised to unit variance it becomes a feature the model must predict as precisely as a
# thigh's swing. On Bandai: a bone-offset channel (LowerLeg_R.pos_z) differing between takes by
# 1e-5 m and ten off-axis knee, toe and clavicle angles spreading under 0.6 degrees. Modelled,
# they carried the runaways of the valence-3 zones (proud, happy: a re-seed every 13-15 s, led
# by that offset channel at 40 standard deviations); fixed at their means, no zone of the
# labels' range re-seeds in a minute (walknet/data/LICENSE-checkpoint.md).
MIN_FEATURE_STD = 1e-2
# The root's rates are the walk's motion itself: removed only when constant (std under this).
ROOT_RATES = ("root.vel_x", "root.vel_z", "root.yaw_rate")
CONSTANT_STD = 1e-6


@dataclass
class FeatureSpec:
    """Which raw columns the model sees and how they are normalised.

    skeleton, fps, columns: the raw layout (D_raw columns).
    keep:  (D_raw,) bool, False for columns constant over the fitted takes.
    fill:  (D_raw,) the fitted mean of every (relative) raw column; ``decode`` puts it in removed
           columns.
    mean, std: (D,) statistics of the kept columns.
    reference: (G, 4) quaternions (x, y, z, w), one per rotation triple of the raw layout in
           column order (the levelled root first), or None. The model sees each rotation R as
           the exponential map of ``reference^-1 R`` (see :meth:`relative`): the rotation away
           from the fitted takes' mean orientation of that joint. Bandai's rest pose (all
           channels zero) has the thighs turned about 180 degrees from standing, so their
           absolute exponential maps sit at |r| = 2.6-3.7 rad, where a map flips to the other
           side of pi: the thighs' rot_z and rot_x columns spread 2.45 and 1.82 rad (std) over
           two branches, a bimodal target no Gaussian visible unit fits, and the generator's
           hips left the data's range first. Relative to the mean the thighs spread 0.10-0.27
           rad and 99% of every joint's frames lie within 1.4 rad. None: the absolute maps
           themselves (checkpoints written before this).
    """

    skeleton: Skeleton
    fps: float
    columns: list[str]
    keep: np.ndarray
    fill: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    reference: np.ndarray | None = None

    def __post_init__(self):
        self.keep = np.asarray(self.keep, dtype=bool)
        self.fill = np.asarray(self.fill, dtype=float)
        self.mean = np.asarray(self.mean, dtype=float)
        self.std = np.asarray(self.std, dtype=float)
        self._groups = rotation_groups(self.columns)
        if self.reference is not None:
            ref = np.asarray(self.reference, dtype=float)
            if ref.shape != (len(self._groups), 4) or not np.all(np.isfinite(ref)):
                raise ValueError(f"reference must be ({len(self._groups)}, 4) finite "
                                 f"quaternions, one per rotation triple, got shape {ref.shape}")
            self.reference = ref / np.linalg.norm(ref, axis=1, keepdims=True)
            self._cols = _triple_columns(self._groups)
            self._to_relative = _left_product_matrices(self.reference
                                                       * np.array([-1.0, -1.0, -1.0, 1.0]))
            self._to_absolute = _left_product_matrices(self.reference)
        D_raw = len(self.columns)
        if self.keep.shape != (D_raw,) or self.fill.shape != (D_raw,):
            raise ValueError(f"keep and fill must have one entry per column ({D_raw}), got "
                             f"{self.keep.shape} and {self.fill.shape}")
        D = int(self.keep.sum())
        if self.mean.shape != (D,) or self.std.shape != (D,):
            raise ValueError(f"mean and std must have one entry per kept column ({D}), got "
                             f"{self.mean.shape} and {self.std.shape}")
        if not (np.all(np.isfinite(self.std)) and np.all(self.std > 0)):
            raise ValueError("std must be finite and positive")

    @classmethod
    def fit(cls, raws: list[np.ndarray], skeleton: Skeleton, columns: list[str], fps: float,
            tol: float = MIN_FEATURE_STD, relative: bool = True) -> "FeatureSpec":
        """Statistics over all frames of ``raws``; pose columns (positions, rotations, the root's
        height) whose std is below ``tol`` (metres, radians) and root-rate columns (velocities,
        yaw rate) that are constant (std under ``CONSTANT_STD``) are removed and remembered by
        their mean. ``relative``: rotations are taken relative to their mean orientation over
        the takes (see ``reference``)."""
        if not raws:
            raise ValueError("FeatureSpec.fit needs at least one take")
        widths = {np.shape(r)[-1] for r in raws}
        if widths != {len(columns)} or any(np.ndim(r) != 2 for r in raws):
            raise ValueError(f"every take must be (T, {len(columns)}), got widths {sorted(widths)}")
        data = np.concatenate([np.asarray(r, dtype=float) for r in raws])
        if not np.all(np.isfinite(data)):
            raise ValueError("FeatureSpec.fit: the takes have NaN or infinite values")
        reference = None
        if relative:
            groups = rotation_groups(columns)
            reference = np.stack([Rotation.from_rotvec(data[:, g:g + 3]).mean().as_quat()
                                  for g in groups]) if len(groups) else np.zeros((0, 4))
            data = compose_rotations(data, groups, reference, inverse=True)
        mean = data.mean(0)
        std = data.std(0)
        rates = np.isin(columns, ROOT_RATES)
        keep = std >= np.where(rates, CONSTANT_STD, tol)
        if not keep.any():
            raise ValueError("FeatureSpec.fit: every column is constant over the takes")
        log.debug("features: %d of %d raw columns kept", keep.sum(), len(columns))
        return cls(skeleton, float(fps), list(columns), keep, mean, mean[keep], std[keep],
                   reference)

    @property
    def num_features(self) -> int:
        return int(self.keep.sum())

    @property
    def kept_columns(self) -> list[str]:
        return [c for c, k in zip(self.columns, self.keep) if k]

    @property
    def body_rotation_features(self) -> np.ndarray:
        """(L,) the indices, among the features, of the body joints' rotations (not the root's):
        the columns whose spread over time says whether the figure moves."""
        return np.array([i for i, c in enumerate(self.kept_columns)
                         if c.endswith(("rot_x", "rot_y", "rot_z")) and not c.startswith("root.")],
                        dtype=int)

    def encode(self, raw: np.ndarray) -> np.ndarray:
        """Normalised features (..., D) of raw frames (..., D_raw)."""
        raw = np.asarray(raw, dtype=float)
        if raw.shape[-1:] != (len(self.columns),):
            raise ValueError(f"encode expects raw frames with {len(self.columns)} columns, "
                             f"got shape {raw.shape}")
        if not np.all(np.isfinite(raw)):
            raise ValueError("encode: raw frames have NaN or infinite values")
        return (self.relative(raw)[..., self.keep] - self.mean) / self.std

    def decode(self, x: np.ndarray) -> np.ndarray:
        """Raw frames (..., D_raw) of normalised features (..., D); removed columns get ``fill``.
        Rotations come back as scipy's exponential maps (norm at most pi): the same rotations
        as the encoded frames, not necessarily the same branch as a take's continuous maps."""
        return self.absolute(self.decode_relative(x))

    def decode_relative(self, x: np.ndarray) -> np.ndarray:
        """:meth:`decode` left in the :meth:`relative` space (rotations from the reference)."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.num_features,):
            raise ValueError(f"decode expects {self.num_features} features, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("decode: features have NaN or infinite values")
        raw = np.broadcast_to(self.fill, x.shape[:-1] + self.fill.shape).copy()
        raw[..., self.keep] = x * self.std + self.mean
        return raw

    def relative(self, raw: np.ndarray) -> np.ndarray:
        """Raw frames (..., D_raw) with every rotation triple as the exponential map of
        ``reference^-1 R`` (unchanged when there is no reference): the space the statistics,
        the model and range checks work in (radians away from the mean pose)."""
        if self.reference is None:
            return np.asarray(raw, dtype=float)
        return _compose(raw, self._cols, self._to_relative)

    def absolute(self, rel: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`relative`."""
        if self.reference is None:
            return np.asarray(rel, dtype=float)
        return _compose(rel, self._cols, self._to_absolute)

    def to_dict(self) -> dict:
        d = {"skeleton": self.skeleton.to_dict(), "fps": self.fps, "columns": list(self.columns),
             "keep": self.keep.tolist(), "fill": self.fill.tolist(),
             "mean": self.mean.tolist(), "std": self.std.tolist()}
        if self.reference is not None:
            d["reference"] = self.reference.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        try:
            spec = cls(Skeleton.from_dict(d["skeleton"]), float(d["fps"]), list(d["columns"]),
                       d["keep"], d["fill"], d["mean"], d["std"], d.get("reference"))
        except KeyError as e:
            raise ValueError(f"feature spec is missing {e}") from None
        if spec.columns != raw_columns(spec.skeleton):
            raise ValueError("feature spec columns do not match its skeleton's raw layout")
        return spec


# --------------------------------------------------------------------------------------------
# Checks


def worst_roundtrip_mm(motion: Motion, fps: float = 30.0,
                       via_bvh: bool = True) -> tuple[int, float]:
    """(frames, worst error in mm) of features -> Motion (-> BVH text -> Motion when ``via_bvh``)
    against ``motion`` resampled to ``fps``, over every body joint and End Site of every frame."""
    raw, start, _ = motion_to_raw(motion, fps)
    back = raw_to_motion(raw, motion.skeleton, start, fps)
    if via_bvh:
        back = read_bvh(f"<roundtrip of {motion.source or 'motion'}>", scale=motion.skeleton.scale,
                        text=format_bvh(back))
    ref = motion.resample(fps)
    layout = _Layout.of(motion.skeleton)
    body = [j for j in range(motion.skeleton.num_joints) if j not in layout.carriers]
    err = np.linalg.norm(back.world_positions()[:, body] - ref.world_positions()[:, body], axis=-1)
    worst = float(err.max())
    ends_ref, ends_back = ref.world_end_sites(), back.world_end_sites()
    for j in ends_ref:
        if j in body:
            worst = max(worst, float(np.linalg.norm(ends_back[j] - ends_ref[j], axis=-1).max()))
    if not math.isfinite(worst):
        raise ValueError("round trip produced non-finite positions")
    return ref.num_frames, worst * 1000.0
