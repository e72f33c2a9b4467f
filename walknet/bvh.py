"""BVH reading, writing and forward kinematics.

Owner of the two shared types :class:`Skeleton` and :class:`Motion`.

Conventions (the one place where the file's conventions are converted):

* Files are in the units they were recorded in; the library works in metres. ``read_bvh(...,
  scale=s)`` multiplies every offset and position channel by ``s`` (metres per file unit) and
  ``write_bvh`` divides by it again. The default ``scale="auto"`` picks centimetres, inches, metres
  or millimetres, whichever makes the first frame's figure a human height (1.0-2.3 m), and logs the
  choice; it falls back to centimetres with a warning when none does. Bandai is centimetres; the
  MoDa take, though documented as centimetres, is a 0.6 m figure in centimetres and a 1.52 m one
  in inches, so it reads as inches.
* The up axis stays the file's (Y up for both corpora); ``Skeleton.up_axis`` records it. Physics
  converts to MuJoCo's Z up in ``physics``, not here.
* A joint's local translation is its position channels when it has them (they replace the OFFSET,
  which is what both corpora record: Bandai's non-root joints repeat their offset in their position
  channels, and the roots' offsets are not added) and its OFFSET otherwise.
* Rotations are intrinsic Euler angles in the joint's channel order, in degrees, converted with
  scipy (``"ZXY"`` upper case = intrinsic); inside the library they are unit quaternions in scipy's
  (x, y, z, w) order.
"""
from __future__ import annotations

import gzip
import hashlib
import logging
import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

log = logging.getLogger(__name__)

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
VALID_CHANNELS = POSITION_CHANNELS + ROTATION_CHANNELS


class BVHError(ValueError):
    """A BVH file that cannot be read, naming the file, the line and what was expected."""

    def __init__(self, path, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        self.detail = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclass
class Skeleton:
    """A joint hierarchy.

    names:     J joint names, parents before children (file order).
    parents:   (J,) int, -1 for a root.
    offsets:   (J, 3) rest offsets from the parent, metres.
    channels:  J tuples of channel names in file order (may be empty).
    end_sites: joint index -> (3,) End Site offset in metres.
    scale:     metres per file unit (0.01 for centimetre files).
    up_axis:   "y" or "z", the file's vertical axis.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)
    scale: float = 0.01
    up_axis: str = "y"

    def __post_init__(self):
        self.parents = np.asarray(self.parents, dtype=int)
        self.offsets = np.asarray(self.offsets, dtype=float).reshape(-1, 3)
        self.channels = [tuple(c) for c in self.channels]

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r}; joints are {self.names}") from None

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def depth(self, j: int) -> int:
        """How many joints lie above joint ``j`` (0 for the root)."""
        d = 0
        while self.parents[j] >= 0:
            j = int(self.parents[j])
            d += 1
        return d

    def has_position(self, j: int) -> bool:
        return any(c in POSITION_CHANNELS for c in self.channels[j])

    def has_rotation(self, j: int) -> bool:
        return any(c in ROTATION_CHANNELS for c in self.channels[j])

    def rotation_order(self, j: int) -> str:
        """Intrinsic scipy order such as ``"ZXY"`` ('' for a joint without rotation channels)."""
        return "".join(c[0] for c in self.channels[j] if c in ROTATION_CHANNELS)

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def root_index(self) -> int:
        """The joint that carries the body's floor motion.

        A root whose only child has position channels of its own is a carrier (Bandai's
        ``joint_Root`` above ``Hips``); the body root is the first joint below such carriers.
        """
        j = int(np.flatnonzero(self.parents < 0)[0])
        while True:
            kids = self.children(j)
            if len(kids) == 1 and self.has_position(kids[0]):
                j = kids[0]
            else:
                return j

    def fingerprint(self) -> str:
        """A short hash of what makes two skeletons interchangeable for a model: names, parents,
        channel layout and the offsets (to the centimetre) that the motion does not override.

        Offsets of joints with position channels are left out because the channels replace them
        (Bandai writes a different, unused Hips OFFSET in different takes of one skeleton);
        centimetre rounding absorbs sub-millimetre differences between takes. A finer comparison
        is ``walknet.corpus.skeleton_difference``.
        """
        h = hashlib.sha1()
        h.update("|".join(self.names).encode())
        h.update(self.parents.astype(np.int64).tobytes())
        h.update("|".join(",".join(c) for c in self.channels).encode())
        fixed = np.array([not self.has_position(j) for j in range(self.num_joints)])
        h.update(np.round(self.offsets[fixed] * 100).astype(np.int64).tobytes())
        return h.hexdigest()[:16]

    def to_dict(self) -> dict:
        return {
            "names": list(self.names),
            "parents": self.parents.tolist(),
            "offsets": self.offsets.tolist(),
            "channels": [list(c) for c in self.channels],
            "end_sites": {str(k): np.asarray(v).tolist() for k, v in self.end_sites.items()},
            "scale": self.scale,
            "up_axis": self.up_axis,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        return cls(
            names=list(d["names"]),
            parents=np.asarray(d["parents"], dtype=int),
            offsets=np.asarray(d["offsets"], dtype=float),
            channels=[tuple(c) for c in d["channels"]],
            end_sites={int(k): np.asarray(v, dtype=float) for k, v in d.get("end_sites", {}).items()},
            scale=float(d.get("scale", 0.01)),
            up_axis=d.get("up_axis", "y"),
        )


@dataclass
class Pose:
    """One frame: local joint rotations and translations on a skeleton (the root's translation and
    rotation are its world pose, metres, the file's up axis).

    rotations:    (J, 4) local unit quaternions (x, y, z, w).
    translations: (J, 3) local translations, metres.
    """

    skeleton: Skeleton
    rotations: np.ndarray
    translations: np.ndarray

    def world_positions(self) -> np.ndarray:
        """(J, 3) world joint positions, metres."""
        return forward_kinematics(self.skeleton, self.rotations[None], self.translations[None])[0][0]


@dataclass
class Motion:
    """Frames of local joint rotations and translations on a skeleton.

    rotations:    (T, J, 4) local unit quaternions, scipy (x, y, z, w) order.
    translations: (T, J, 3) local translations in metres (the offset where a joint has no
                  position channels).
    fps:          frames per second.
    """

    skeleton: Skeleton
    rotations: np.ndarray
    translations: np.ndarray
    fps: float
    source: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    def world_positions(self) -> np.ndarray:
        """(T, J, 3) world joint positions in metres, the file's up axis."""
        return forward_kinematics(self.skeleton, self.rotations, self.translations)[0]

    def world_end_sites(self) -> dict[int, np.ndarray]:
        """joint index -> (T, 3) world position of that joint's End Site."""
        pos, rot = forward_kinematics(self.skeleton, self.rotations, self.translations)
        out = {}
        for j, off in self.skeleton.end_sites.items():
            out[j] = pos[:, j] + Rotation.from_quat(rot[:, j]).apply(off)
        return out

    def frame(self, t: int) -> Pose:
        return Pose(self.skeleton, self.rotations[t].copy(), self.translations[t].copy())

    @classmethod
    def from_poses(cls, poses: list[Pose], fps: float, source: str = "") -> "Motion":
        if not poses:
            raise ValueError("a Motion needs at least one pose")
        return cls(poses[0].skeleton, np.stack([p.rotations for p in poses]),
                   np.stack([p.translations for p in poses]), fps, source)

    def slice(self, start: int, stop: int | None = None) -> "Motion":
        return Motion(self.skeleton, self.rotations[start:stop].copy(),
                      self.translations[start:stop].copy(), self.fps, self.source)

    def resample(self, fps: float) -> "Motion":
        """Resample to ``fps``: every k-th frame when the ratio is an integer, slerp otherwise."""
        if math.isclose(fps, self.fps, rel_tol=1e-6):
            return self
        ratio = self.fps / fps
        T = self.num_frames
        if abs(ratio - round(ratio)) < 1e-3 and round(ratio) >= 1:
            k = int(round(ratio))
            return Motion(self.skeleton, self.rotations[::k].copy(), self.translations[::k].copy(),
                          fps, self.source)
        times = np.arange(T) / self.fps
        new_t = np.arange(0.0, times[-1] + 1e-9, 1.0 / fps)
        J = self.skeleton.num_joints
        rots = np.empty((len(new_t), J, 4))
        for j in range(J):
            rots[:, j] = Slerp(times, Rotation.from_quat(self.rotations[:, j]))(new_t).as_quat()
        trans = np.stack([np.stack([np.interp(new_t, times, self.translations[:, j, a])
                                    for a in range(3)], -1) for j in range(J)], 1)
        return Motion(self.skeleton, rots, trans, fps, self.source)


def forward_kinematics(skeleton: Skeleton, rotations: np.ndarray, translations: np.ndarray):
    """World positions (T, J, 3) and world rotations (T, J, 4) from local ones.

    rotations: (T, J, 4) local quaternions (x, y, z, w); translations: (T, J, 3) metres.
    """
    T, J = rotations.shape[:2]
    pos = np.empty((T, J, 3))
    rot = np.empty((T, J, 4))
    world = [None] * J
    for j in range(J):
        p = skeleton.parents[j]
        local = Rotation.from_quat(rotations[:, j])
        if p < 0:
            world[j] = local
            pos[:, j] = translations[:, j]
        else:
            world[j] = world[p] * local
            pos[:, j] = pos[:, p] + world[p].apply(translations[:, j])
        rot[:, j] = world[j].as_quat()
    return pos, rot


# --------------------------------------------------------------------------------------------
# Reading


def _open_text(path: Path) -> str:
    try:
        if str(path).endswith(".gz"):
            with gzip.open(path, "rb") as f:
                raw = f.read()
        else:
            raw = path.read_bytes()
    except (OSError, EOFError, gzip.BadGzipFile, zlib.error) as e:
        raise BVHError(path, None, f"cannot read the file ({e})") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        try:
            return raw.decode("latin-1")
        except UnicodeDecodeError as e:  # pragma: no cover - latin-1 decodes any byte
            raise BVHError(path, None, f"not a text file ({e})") from None


def _finite(path, lineno, tok, what):
    try:
        v = float(tok)
    except ValueError:
        raise BVHError(path, lineno, f"expected a number for {what}, got {tok!r}") from None
    if not math.isfinite(v):
        raise BVHError(path, lineno, f"expected a finite number for {what}, got {tok!r}")
    return v


UNIT_CANDIDATES = (("centimetres", 0.01), ("inches", 0.0254), ("metres", 1.0), ("millimetres", 0.001))
HUMAN_HEIGHT_M = (1.0, 2.3)


def guess_scale(skeleton_unscaled: "Skeleton", first_frame: np.ndarray, up_axis: str = "y") -> float:
    """Metres per file unit that makes the first frame's figure human-sized.

    skeleton_unscaled: a Skeleton in file units (scale 1); first_frame: (C,) channel values.
    """
    rot, trans = channels_to_local(skeleton_unscaled, first_frame[None])
    pos, wrot = forward_kinematics(skeleton_unscaled, rot, trans)
    pts = [pos[0]]
    for j, off in skeleton_unscaled.end_sites.items():
        pts.append((pos[0, j] + Rotation.from_quat(wrot[0, j]).apply(off))[None])
    pts = np.concatenate(pts)
    axis = "xyz".index(up_axis)
    height = float(np.ptp(pts[:, axis]))
    for name, s in UNIT_CANDIDATES:
        if HUMAN_HEIGHT_M[0] <= height * s <= HUMAN_HEIGHT_M[1]:
            log.debug("units: %s (figure %.2f m tall)", name, height * s)
            return s
    log.warning("units: no unit makes the figure a human height (%.3g file units); assuming "
                "centimetres", height)
    return 0.01


def read_bvh(path, scale: float | str = "auto", up_axis: str = "y",
             text: str | None = None) -> Motion:
    """Read a ``.bvh`` or ``.bvh.gz`` file into a :class:`Motion` (metres, file's up axis).

    Raises :class:`BVHError` naming the file and line for any malformed input.
    """
    path = Path(path)
    if text is None:
        text = _open_text(path)
    lines = text.splitlines()
    # Tokens with their line numbers; the hierarchy is whitespace-separated and line-agnostic.
    i = 0
    n = len(lines)

    def tokens_of(k):
        return lines[k].split()

    # Skip blank lines to the HIERARCHY keyword.
    while i < n and not lines[i].strip():
        i += 1
    if i >= n:
        raise BVHError(path, None, "empty file: expected 'HIERARCHY'")
    if tokens_of(i)[0] != "HIERARCHY":
        raise BVHError(path, i + 1, f"expected 'HIERARCHY', got {lines[i].strip()[:40]!r}")
    i += 1

    # Flatten the hierarchy part into (token, line) pairs up to MOTION.
    toks: list[tuple[str, int]] = []
    motion_line = None
    while i < n:
        t = tokens_of(i)
        if t and t[0] == "MOTION":
            motion_line = i
            break
        toks.extend((tok, i + 1) for tok in t)
        i += 1
    if motion_line is None:
        raise BVHError(path, n, "file ends inside the hierarchy: expected 'MOTION'")

    names, parents, offsets, channels, end_sites = [], [], [], [], {}
    pos = 0

    def expect(word=None, what=None):
        nonlocal pos
        if pos >= len(toks):
            raise BVHError(path, motion_line + 1,
                           f"hierarchy ends early: expected {what or repr(word)} before 'MOTION'")
        tok, ln = toks[pos]
        if word is not None and tok != word:
            raise BVHError(path, ln, f"expected {what or repr(word)}, got {tok!r}")
        pos += 1
        return tok, ln

    def parse_offset():
        expect("OFFSET")
        return [_finite(path, expect(what="an offset value")[1], toks[pos - 1][0], "OFFSET")
                for _ in range(3)]

    def parse_joint(parent):
        _, ln = expect(what="a joint name")
        name = toks[pos - 1][0]
        if name in ("{", "}"):
            raise BVHError(path, ln, f"expected a joint name, got {name!r}")
        expect("{")
        j = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append(parse_offset())
        tok, ln = expect("CHANNELS")
        tok, ln = expect(what="a channel count")
        try:
            count = int(tok)
        except ValueError:
            raise BVHError(path, ln, f"expected a channel count, got {tok!r}") from None
        if count < 0 or count > 6:
            raise BVHError(path, ln, f"expected a channel count between 0 and 6, got {count}")
        chans = []
        for _ in range(count):
            tok, ln = expect(what="a channel name")
            if tok not in VALID_CHANNELS:
                raise BVHError(path, ln, f"unknown channel {tok!r}; expected one of {VALID_CHANNELS}")
            if tok in chans:
                raise BVHError(path, ln, f"channel {tok!r} appears twice in joint {name!r}")
            chans.append(tok)
        channels.append(tuple(chans))
        while True:
            tok, ln = expect(what="'JOINT', 'End Site' or '}'")
            if tok == "}":
                return
            if tok == "JOINT":
                parse_joint(j)
            elif tok == "End":
                expect("Site")
                expect("{")
                end_sites[j] = parse_offset()
                expect("}", "'}' closing the End Site")
            else:
                raise BVHError(path, ln, f"expected 'JOINT', 'End Site' or '}}', got {tok!r}")

    tok, ln = expect("ROOT")
    parse_joint(-1)
    while pos < len(toks):
        tok, ln = toks[pos]
        if tok != "ROOT":
            raise BVHError(path, ln, f"expected 'ROOT' or 'MOTION' after the hierarchy, got {tok!r}"
                           " (unbalanced braces?)")
        pos += 1
        parse_joint(-1)

    # MOTION section.
    i = motion_line + 1
    if i >= n:
        raise BVHError(path, i, "file ends after 'MOTION': expected 'Frames:'")
    t = lines[i].replace(":", " : ").split()
    if len(t) < 3 or t[0] != "Frames" or t[1] != ":":
        raise BVHError(path, i + 1, f"expected 'Frames: N', got {lines[i].strip()[:40]!r}")
    try:
        num_frames = int(t[2])
    except ValueError:
        raise BVHError(path, i + 1, f"expected an integer frame count, got {t[2]!r}") from None
    if num_frames < 1:
        raise BVHError(path, i + 1, f"expected at least one frame, got {num_frames}")
    i += 1
    if i >= n:
        raise BVHError(path, i, "file ends after 'Frames:': expected 'Frame Time:'")
    t = lines[i].replace(":", " : ").split()
    if len(t) < 4 or t[0] != "Frame" or t[1] != "Time" or t[2] != ":":
        raise BVHError(path, i + 1, f"expected 'Frame Time: S', got {lines[i].strip()[:40]!r}")
    frame_time = _finite(path, i + 1, t[3], "Frame Time")
    if frame_time <= 0 or not math.isfinite(1.0 / frame_time):
        raise BVHError(path, i + 1, f"expected a positive frame time, got {frame_time}")
    i += 1
    if num_frames > n - i:  # before allocating: a corrupt count must not exhaust memory
        raise BVHError(path, n, f"file is truncated: expected {num_frames} frames, found at most "
                       f"{n - i} lines")

    width = sum(len(c) for c in channels)
    data = np.empty((num_frames, width))
    f = 0
    while i < n and f < num_frames:
        line = lines[i]
        if line.strip():
            vals = line.split()
            if len(vals) != width:
                raise BVHError(path, i + 1, f"frame {f}: expected {width} values, got {len(vals)}")
            try:
                row = np.array(vals, dtype=float)
            except ValueError:
                bad = next(v for v in vals if not _is_float(v))
                raise BVHError(path, i + 1, f"frame {f}: expected a number, got {bad!r}") from None
            if not np.all(np.isfinite(row)):
                raise BVHError(path, i + 1, f"frame {f}: expected finite values, got NaN or infinity")
            data[f] = row
            f += 1
        i += 1
    if f < num_frames:
        raise BVHError(path, n, f"file is truncated: expected {num_frames} frames, found {f}")
    while i < n:
        if lines[i].strip():
            raise BVHError(path, i + 1, f"expected end of file after {num_frames} frames, "
                           f"got more data")
        i += 1

    if isinstance(scale, str):
        if scale != "auto":
            raise ValueError(f"scale must be a number of metres per file unit or 'auto', got {scale!r}")
        raw_skel = Skeleton(names, np.array(parents), np.array(offsets, dtype=float), channels,
                            {k: np.array(v, dtype=float) for k, v in end_sites.items()}, 1.0, up_axis)
        scale = guess_scale(raw_skel, data[0], up_axis)
    skel = Skeleton(names, np.array(parents), np.array(offsets, dtype=float) * scale, channels,
                    {k: np.array(v) * scale for k, v in end_sites.items()}, scale, up_axis)
    rotations, translations = channels_to_local(skel, data)
    return Motion(skel, rotations, translations, 1.0 / frame_time, str(path))


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def channels_to_local(skeleton: Skeleton, data: np.ndarray):
    """File channel values (T, C) to local quaternions (T, J, 4) and translations (T, J, 3) m."""
    T = data.shape[0]
    J = skeleton.num_joints
    rotations = np.zeros((T, J, 4))
    rotations[..., 3] = 1.0
    translations = np.broadcast_to(skeleton.offsets, (T, J, 3)).copy()
    col = 0
    for j, chans in enumerate(skeleton.channels):
        cols = {c: col + k for k, c in enumerate(chans)}
        col += len(chans)
        for a, c in enumerate(POSITION_CHANNELS):
            if c in cols:
                translations[:, j, a] = data[:, cols[c]] * skeleton.scale
        order = skeleton.rotation_order(j)
        if order:
            angles = data[:, [cols[f"{ax}rotation"] for ax in order]]
            rotations[:, j] = Rotation.from_euler(order, angles, degrees=True).as_quat()
    return rotations, translations


def _channel_euler(rot: Rotation, order: str, name: str) -> np.ndarray:
    """Angles (T, len(order)) in degrees for a joint's rotation channels in ``order``.

    A joint with fewer than three rotation channels gets the leading angles of the sequence
    completed with its missing axes (exact when the rotation is about its channels' axes only);
    what its channels cannot hold is dropped with a logged warning.
    """
    full = order + "".join(a for a in "XYZ" if a not in order)
    eul = rot.as_euler(full, degrees=True)[:, :len(order)]
    if len(order) < 3:
        lost = (Rotation.from_euler(order, eul, degrees=True).inv() * rot).magnitude().max()
        if lost > 1e-6:
            log.warning("joint %s: its %s channels cannot hold its rotation; dropped up to %.3g "
                        "degrees", name, order, math.degrees(lost))
    return eul


def local_to_channels(skeleton: Skeleton, rotations: np.ndarray, translations: np.ndarray):
    """Inverse of :func:`channels_to_local`: (T, C) channel values in file units and degrees.

    Joints without rotation (position) channels cannot record a rotation (a translation other
    than their offset); such values are dropped with a logged warning.
    """
    T = rotations.shape[0]
    out = np.zeros((T, skeleton.num_channels))
    col = 0
    for j, chans in enumerate(skeleton.channels):
        name = skeleton.names[j]
        order = skeleton.rotation_order(j)
        rot = Rotation.from_quat(rotations[:, j])
        if order:
            eul = _channel_euler(rot, order, name)
            eul = np.rad2deg(np.unwrap(np.deg2rad(eul), axis=0))  # no 360° jumps for editors
        elif rot.magnitude().max() > 1e-9:
            log.warning("joint %s has no rotation channels; its rotation (up to %.3g degrees) is "
                        "not written", name, math.degrees(rot.magnitude().max()))
        moved = np.abs(translations[:, j] - skeleton.offsets[j]).max(0) > 1e-9
        if any(m and c not in chans for m, c in zip(moved, POSITION_CHANNELS)):
            log.warning("joint %s moves along an axis it has no position channel for; the file "
                        "keeps its offset there", name)
        for k, c in enumerate(chans):
            if c in POSITION_CHANNELS:
                out[:, col + k] = translations[:, j, POSITION_CHANNELS.index(c)] / skeleton.scale
            else:
                out[:, col + k] = eul[:, order.index(c[0])]
        col += len(chans)
    return out


def format_bvh(motion: Motion) -> str:
    """The BVH text of ``motion`` (file units, the skeleton's channel layout)."""
    sk = motion.skeleton
    out = ["HIERARCHY"]

    def fmt(v):
        return " ".join(f"{x / sk.scale:.6f}" for x in v)

    def write(j, depth):
        ind = "  " * depth
        kw = "ROOT" if sk.parents[j] < 0 else "JOINT"
        out.append(f"{ind}{kw} {sk.names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}  OFFSET {fmt(sk.offsets[j])}")
        out.append(f"{ind}  CHANNELS {len(sk.channels[j])} {' '.join(sk.channels[j])}".rstrip())
        for c in sk.children(j):
            write(c, depth + 1)
        if j in sk.end_sites:
            out.append(f"{ind}  End Site")
            out.append(f"{ind}  {{")
            out.append(f"{ind}    OFFSET {fmt(sk.end_sites[j])}")
            out.append(f"{ind}  }}")
        out.append(f"{ind}}}")

    for r in np.flatnonzero(sk.parents < 0):
        write(int(r), 0)
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {1.0 / motion.fps:.8f}")
    data = local_to_channels(sk, motion.rotations, motion.translations)
    out.extend(" ".join(f"{v:.6f}" for v in row) for row in data)
    return "\n".join(out) + "\n"


def write_bvh(path, motion: Motion) -> None:
    """Write ``motion`` as BVH (gzip when the name ends in ``.gz``), atomically: a crash midway
    never leaves a half-written file in place of a user's existing one."""
    path = Path(path)
    text = format_bvh(motion)
    tmp = path.with_name(path.name + ".tmp")
    if str(path).endswith(".gz"):
        with gzip.open(tmp, "wt") as f:
            f.write(text)
    else:
        tmp.write_text(text)
    os.replace(tmp, path)
