"""Stance anchoring: the reference moved so that the foot it stands on neither slides nor hovers.

A kinematic walk moves its root by integrated velocities (the FCRBM's output, or a recorded
take's root channel), and nothing ties that path to the feet: the foot that should carry the
body slides over the floor (generated walks at the corners of the descriptor space: 0.5-1.1 m/s
median floor-plane speed of a low foot, against 0.06 m/s in a recorded walk) or hovers a few
centimetres above it while the other foot swings, a walk with a flight phase. A physical body
cannot follow either: its standing foot sticks where it landed, and a body with no foot on the
floor falls. The balance controller then had no stance foot to plan with in 20-68 % of the
frames of such walks.

Anchoring moves the whole reference pose, frame by frame and causally (so a live stream gets it
too), by a floor-plane offset that accumulates minus the slip of its standing foot, and by a
vertical offset that puts that foot on the floor. Joint angles are untouched: the walk keeps its
posture and its steps, and travels as far as its steps carry it. Which foot stands comes from
the feet themselves (:func:`stance_weights`): the slower foot unless it moves or hovers like a
foot in flight, the other one too while it is about as slow and as low (double support), each
fading in and out over a band so the offsets change smoothly. The offsets are what the tracker
reports as the reference's path repair (``TrackResult.anchor``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from physics.repair import foot_bodies, sole_motion, subtree_geoms


@dataclass
class AnchorConfig:
    """Bands (from, to) over which a foot's stance weight fades from 1 to 0; m/s and metres.

    flight_speed, flight_height: the slower foot stands unless its lowest point moves faster
    than this in the floor plane, or is this high above the floor (a run's flight, a jump).
    other_speed, other_height: the other foot stands too while it is at most this much faster
    than the slower one and at most this much higher (double support; a swing foot skimming
    the floor moves metres per second faster).
    vertical: also put the standing foot on the floor (False: floor-plane anchoring only), where
    it is more than vertical_deadband above or below it (the planting repair of the balance
    mode, physics.repair, settles the last centimetre foot by foot).
    """

    flight_speed: tuple[float, float] = (1.5, 2.5)
    flight_height: tuple[float, float] = (0.08, 0.15)
    other_speed: tuple[float, float] = (0.3, 1.0)
    other_height: tuple[float, float] = (0.03, 0.06)
    vertical: bool = True
    vertical_deadband: float = 0.01

    def __post_init__(self):
        for name in ("flight_speed", "flight_height", "other_speed", "other_height"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
                raise ValueError(f"AnchorConfig.{name} must be a band 0 <= from < to, "
                                 f"got {(lo, hi)}")
        if not (math.isfinite(self.vertical_deadband) and self.vertical_deadband >= 0):
            raise ValueError("AnchorConfig.vertical_deadband must be >= 0, got "
                             f"{self.vertical_deadband}")


def fade(x, band: tuple[float, float]):
    """1 at or below ``band[0]``, 0 at or above ``band[1]``, linear between (elementwise)."""
    lo, hi = band
    return np.clip((hi - np.asarray(x, dtype=float)) / (hi - lo), 0.0, 1.0)


def stance_weights(speed: np.ndarray, height: np.ndarray, config: AnchorConfig) -> np.ndarray:
    """(F,) how much each foot stands, in [0, 1].

    speed: (F,) floor-plane speed (m/s) of each foot's lowest point, as a material point of the
    foot (a rolling foot's contact point is at rest); height: (F,) that point's height above
    the floor (m, negative below it).
    """
    speed = np.asarray(speed, dtype=float)
    height = np.asarray(height, dtype=float)
    s = int(np.argmin(speed))
    w = fade(speed - speed[s], config.other_speed) * fade(height - height[s], config.other_height)
    w[s] = float(fade(speed[s], config.flight_speed) * fade(height[s], config.flight_height))
    return w


def stance_correction(velocity: np.ndarray, height: np.ndarray, weights: np.ndarray
                      ) -> tuple[np.ndarray, float]:
    """((2,) floor-plane slip velocity of the stance, m/s; its height above the floor, m).

    velocity: (F, 2) floor-plane velocities of the feet's lowest points; height: (F,);
    weights: (F,) from :func:`stance_weights`. Weighted means, faded towards zero where the
    weights sum to less than one (a foot lifting into flight hands the body over gradually).
    """
    w = np.asarray(weights, dtype=float)
    norm = max(float(w.sum()), 1.0)
    slip = (w[:, None] * np.asarray(velocity, dtype=float)).sum(axis=0) / norm
    return slip, float((w * np.asarray(height, dtype=float)).sum() / norm)


class StanceAnchor:
    """Anchors a stream of reference qpos frames to their standing feet (module docstring).

    State: the floor-plane offset accumulated so far and the previous frame as given. Call it
    with each new frame, in order; :meth:`reset` forgets both (a new reference).
    """

    def __init__(self, model: mujoco.MjModel, sole_geoms: list[str],
                 config: AnchorConfig | None = None):
        if model.njnt < 1 or model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError("stance anchoring needs a model whose first joint is a free joint")
        self.model, self.config = model, config or AnchorConfig()
        self.feet = foot_bodies(model, sole_geoms)
        self._geoms = [subtree_geoms(model, b) for b in self.feet]
        self._floor = [g for g in range(model.ngeom) if model.geom_bodyid[g] == 0]
        self._data = mujoco.MjData(model)
        self._v = np.zeros(model.nv)
        self._jac = np.zeros((3, model.nv))
        self.reset()

    def reset(self) -> None:
        self.offset = np.zeros(3)     # (x, y, z) metres added to the root, MuJoCo's world
        self._previous: np.ndarray | None = None

    def __call__(self, qpos: np.ndarray, fps: float) -> np.ndarray:
        """(nq,) the frame ``qpos`` (as given, ``fps`` after the previous one) anchored."""
        q = np.asarray(qpos, dtype=float)
        prev, self._previous = self._previous, q.copy()
        height, vel = sole_motion(self.model, self._data, self._geoms, self._floor,
                                  q if prev is None else prev, q, fps, self._v, self._jac)
        vel = vel[:, :2]
        slip, above = stance_correction(vel, height,
                                        stance_weights(np.hypot(vel[:, 0], vel[:, 1]), height,
                                                       self.config))
        if prev is not None:
            self.offset[:2] -= slip / fps
        band = self.config.vertical_deadband
        self.offset[2] = (-math.copysign(max(abs(above) - band, 0.0), above)
                          if self.config.vertical else 0.0)
        out = q.copy()
        out[:3] += self.offset
        return out

    def anchor_all(self, qpos: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
        """((T, nq) anchored frames, (T, 3) offsets added to their roots) of a whole take,
        from a fresh start (as a stream of the same frames would be anchored)."""
        self.reset()
        out = np.array([self(q, fps) for q in np.asarray(qpos, dtype=float)])
        return out, out[:, :3] - np.asarray(qpos, dtype=float)[:, :3]
