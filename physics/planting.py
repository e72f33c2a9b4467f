"""A live stream's feet planted causally: each frame planted once, as the figure reaches it.

A whole take's reference plants its feet over the take at once
(:meth:`physics.reference.MotionReference._plant_feet`): each planted sole rolled flat about its
lowest point (one turn per stance), its toes turned flat, then the foot moved down or up onto
the floor (faded in and out around the stance), each step by leg inverse kinematics. A live
stream (:class:`physics.reference.StreamReference`) sees a window of a few frames; planting the
whole window again every frame made the live balance mode three times as costly (502 ms per
simulated second against 168 on a recorded walk; 296 this way). Here the same corrections are
computed over the window
as the stream gave it, and applied by inverse kinematics only to the present frame and those
ahead of it; the present frame is then kept as planted, so that later windows reuse it as it
was (its neighbours' derivatives see the same pose the controller tracked) and its inverse
kinematics is not solved again. On the 26 generated walks of ``bench_balance.py --generated
--stream --lookahead 2`` it took the falls from 207 to 177 (the window planted in full every
frame: 169).

What the window cannot see, it cannot plant: a landing beyond the frames ahead fades in only
from the frames that show it, and a stance's flattening turn is the mean over its flat frames
within the window (the whole take's is over the whole stance).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from physics.repair import RepairConfig, fade_around_stances, flatten_rotations, lock_feet


def _turned(rotvecs: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(..., 3) vectors turned by the (..., 3) world rotation vectors of the same shape."""
    return Rotation.from_rotvec(rotvecs.reshape(-1, 3)).apply(vectors.reshape(-1, 3)).reshape(
        vectors.shape)


def keep_only(cache: dict, keys) -> None:
    """Drop from ``cache`` every entry whose key is not among ``keys`` (a stream window's frames,
    as bytes): what a window no longer holds is not asked for again."""
    keep = set(keys)
    for key in [k for k in cache if k not in keep]:
        del cache[key]


class StreamPlanting:
    """The planted frames of a stream's windows, frame by frame.

    repair: the planting's settings (``plant_height``, ``plant_speed``, ``plant_limit``,
    ``plant_fade_s``, ``flat_max_deg``, ``lock_iterations``, ``lock_damping``).
    """

    def __init__(self, repair: RepairConfig):
        self.repair = repair
        # The frame as pushed (bytes) -> (its planted qpos (nq,), its floor correction before
        # the fade (F,)): the frames the figure has reached that are still in the window (a
        # jump, which restarts the window, forgets them all).
        self._frozen: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._frozen)

    def plant(self, raw, keys: list[bytes], now: int) -> np.ndarray:
        """(T, nq) the window planted.

        raw: the window's :class:`~physics.reference.MotionReference` without planting (its
        floor lift applied), whose kinematics give the corrections; keys: the bytes of its T
        frames as the stream pushed them (they name the frames across windows); now: the index
        of the present frame (the one the figure is at), which is kept as planted from here on,
        with any before it that had no planted version yet (the window's start after a jump).
        """
        repair, fps = self.repair, raw.fps
        T, F = len(keys), len(raw.feet)
        q = raw.qpos.copy()
        values = np.zeros((T, F))
        new = []
        for i, key in enumerate(keys):
            kept = self._frozen.get(key)
            if kept is None:
                new.append(i)
            else:
                q[i], values[i] = kept
        new = np.array(new, dtype=int)
        if len(new):
            planted = raw._planted
            turn = (flatten_rotations(raw.sole_up, planted, fps, repair) if raw._flatten
                    else np.zeros((T, F, 3)))
            arm = (raw.foot_pos - raw.sole_point)[new]
            sub = lock_feet(raw.model, q[new], raw.feet, raw._legs,
                            _turned(turn[new], arm) - arm, repair, data=raw._data,
                            rotations=turn[new])
            if raw._toes and raw._flatten:
                # The toes turn with their foot: their up axis once the sole is flat.
                toe_turn = flatten_rotations(_turned(turn, raw.toe_up), planted, fps, repair)
                sub = lock_feet(raw.model, sub, [t[0] for t in raw._toes],
                                [t[1] for t in raw._toes], np.zeros((len(new), F, 3)), repair,
                                data=raw._data, rotations=toe_turn[new])
            # Only now are the new frames' soles' heights known; the frames kept before keep the
            # values they were planted with, so the fades around a stance run on across windows.
            lowest = np.array([raw.clearance_of(qi) for qi in sub])
            lim = repair.plant_limit
            values[new] = np.where(planted[new], np.clip(-lowest, -lim, lim), 0.0)
            down = np.zeros((len(new), F, 3))
            down[..., 2] = fade_around_stances(values[..., None], planted, fps,
                                               repair.plant_fade_s)[new, :, 0]
            q[new] = lock_feet(raw.model, sub, raw.feet, raw._legs, down, repair,
                               data=raw._data)
        for i in new[new <= now]:
            self._frozen[keys[i]] = (q[i].copy(), values[i].copy())
        keep_only(self._frozen, keys)
        return q
