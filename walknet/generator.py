"""Walking on demand: the trained FCRBM run forward one frame at a time under a descriptor.

Each agent keeps its last N normalised frames (the past window). A step conditions the FCRBM on
that window and the agent's descriptor, starts the visible units at the last frame, runs
``n_gibbs`` alternating Gibbs iterations with sampled hidden units and mean visible units, and
finishes with one mean-field pass (Taylor's generation scheme: the sampled hidden states keep the
gait alive, the mean-field pass removes the sampling noise from the emitted frame). The frame is
decoded to Poses by :class:`walknet.features.BatchPoseDecoder`, which integrates each root's path
and, with ``GeneratorConfig.foot_lock``, shifts it so a planted foot stays where it landed
(:mod:`walknet.footlock`; the model's window keeps its own predictions).

Speed: everything that depends on the descriptor alone is computed when it changes, not per
frame. One agent (:class:`Generator`) multiplies the factors out into plain matrices for its
descriptor (past -> biases, visible -> hidden), a quarter of the factored form's memory traffic
per frame; many agents (:class:`BatchGenerator`) keep the factored form, whose big past projection
is then one matrix product for all agents. The hidden units' random numbers come from a
counter-based hash of (agent seed, frame, unit), drawn for a block of frames and all agents at
once; so agent i of a BatchGenerator walks like a Generator with the same seed, whatever the other
agents do (equal up to float32 rounding between the two forms of the products).

Safety: a frame with a non-finite value, a root-mean-square over its (normalised) features beyond
``runaway_rms`` or a single feature beyond ``runaway_abs`` standard deviations means the chain has
left the data; that agent is re-seeded from the
checkpoint's neutral window, a warning is logged and ``reseeds`` counts it. The figure keeps its
place on the floor and walks on.
"""
from __future__ import annotations

import copy
import logging
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

from walknet.bvh import Motion, Pose
from walknet.checkpoint import Checkpoint, CheckpointMismatch, check_skeleton
from walknet.descriptor import Descriptor
from walknet.evaluation import window_liveliness
from walknet.fcrbm import generation_gains
from walknet.features import (BatchPoseDecoder, PoseDecoder, RootState, motion_to_raw,
                              raw_to_motion)
from walknet.footlock import FootLock, FootLockConfig, foot_point_joints, planted_heights

log = logging.getLogger(__name__)


@dataclass
class GeneratorConfig:
    """Sampling settings.

    n_gibbs:       sampled Gibbs iterations per frame before the final mean-field pass. 1 by
                   choice: more iterations only raise the one-step error on unseen takes (on the
                   shipped model 0.45 at 0, 0.51 at 1, 0.52 at 100), one-minute corner rollouts
                   are stable at 7 of 8 corners with 1 to 5 iterations, 8 with 10 (twice the
                   time per frame) and 5 at 0, where figures freeze
                   (``benchmarks/results/generation.txt``), and 1 is the fewest that
                   still samples the hidden units, so that different seeds give different walks
                   and a crowd does not move in lockstep; each iteration costs two small matrix
                   products. Under the whole ``walknet eval`` (benchmarks/results/eval_gibbs.txt)
                   2, 5 and 10 iterations keep 69, 70 and 72 of the 80 ten-minute corners stable
                   against 68 at 1 (65 at 0, where arousal recognition fails), and no other
                   check changes by more than one feature or 0.03: no check flips, so the
                   cheapest sampling setting stays.
    sample_hidden: sample the hidden units in those iterations (False: all mean-field, a
                   deterministic walk whatever the seed). Mean-field walks are no easier to
                   balance: the 26 generated walks of bench_balance.py --generated fell 218
                   times (9 without a fall) against 187 (5); the nine affect zones, 30 s each,
                   6 times against 12-15 for three seeds of sampled walks.
    runaway_rms:   a frame whose RMS over its normalised features exceeds this is a runaway
                   (recorded Bandai frames reach 3.6 in the shipped model's features, 5.9 with
                   the near-constant columns the earlier one kept).
    runaway_abs:   so is a frame with any one feature beyond this many standard deviations.
                   Recorded frames reach 16 (a forearm's twist), 45 with the earlier features
                   (toe and knee off-axis angles of tiny spread), so a per-feature bound near 8
                   would re-seed real frames.
    foot_lock:     shift the root so a planted foot stays put (:mod:`walknet.footlock`). Off by
                   default: on the earlier shipped model (68 features) it cut a neutral walk's
                   kinematic foot sliding from 23 to 6 cm/s, but the root then inherits the legs'
                   frame-to-frame jitter (planar acceleration 11.4 m/s^2 RMS against 2.7 without
                   and 3.3 in recorded walks), and a physics tracker following it needs 1.6 times
                   the assist (1.18 against 0.72 m g). Off: the root path is the integral of the
                   model's predicted velocities. In the balance mode the 26 generated walks of
                   bench_balance.py --generated, generated with it (before hold_coupling), fell
                   186 times (7 without a fall) against 188 (8): the tracker's own stance
                   anchoring already holds the planted feet.
    lock:          the foot lock's thresholds.
    bound_gains:   hold every context gain within the range the training descriptors gave it
                   (the checkpoint's :class:`walknet.fcrbm.GainBounds`; files without them are
                   unbounded). Inside the training contexts nothing changes; beyond them (valence
                   or arousal 0 or 4, combinations no take has) a factor follows the descriptor
                   until it reaches its trained extreme, where a linear gain would drive it
                   harder than any training window did. On by default: on the shipped model 68
                   instead of 62 of the 80 corners of the descriptor space stay stable for 10
                   minutes, with no re-seed instead of 34, and the unseen calm corner lies between
                   its neighbours in 3 of 5 features instead of 1; every check inside the training
                   contexts is the same (walknet/data/LICENSE-checkpoint.md, "Gain bounds"; on the
                   model before the free-running fine-tuning it traded runaways for frozen
                   figures). A single agent whose gains are held steps in the factored form, not
                   the collapsed one (held gains are not linear in z): about twice the time per
                   frame.
    hold_coupling: beyond the labels' valence and arousal (1-3, ``LABEL_AFFECT_RANGE``), take
                   the visible-hidden factor gains and the static biases
                   (``walknet.fcrbm.HELD_GAINS``) at the descriptor with its valence and
                   arousal held to 1-3 (``walknet.fcrbm.generation_gains``); the gains on the past
                   frames still follow it (bounded as above). Inside 1-3 nothing changes. Why:
                   traced on the corners that freeze (the elderly walk at valence 0, arousal 0;
                   the masculine run at valence 4, arousal 0), the extrapolated visible-hidden
                   gains alone freeze the figure, while the same corner with only them held at
                   the labels' range walks. The corners still walk unlike the labels' own
                   (valence 0, arousal 0: 0.39 m/s at 98 steps/min, against 0.46 and 92 unheld
                   and 0.49 and 78 at valence 1, arousal 1). On by default (shipped model,
                   walknet/data/LICENSE-checkpoint.md, "Gain bounds"): 73 instead of 68 of the
                   80 corners stable for 10 minutes (8 fixed, 3 broken; the 7 left all at valence
                   0), 72 against 73 of 80 random descriptors for a minute, every check of
                   ``walknet eval`` inside 1-3 the same; the 26 generated walks of
                   bench_balance.py --generated fell 145 times in 20 s instead of 188 (7 against
                   8 without a fall) and 520 in 60 s instead of 604 in the balance mode. Holding
                   only the visible-hidden gains kept 71 corners, adding the past-to-hidden gains
                   70, all but those 75, all but the past-to-visible ones 72; holding every gain
                   (no extrapolation at all) 76 but makes 0 and 4 mean 1 and 3: the more is held,
                   the nearer that, so the held set stops where the traced freeze was undone.
    freeze_s:      the freeze watchdog's window, seconds (0: no watchdog). An agent whose body
                   has barely moved over the last ``freeze_s`` is re-seeded from the neutral
                   window like a runaway (logged, counted in ``reseeds`` and ``freezes``): its
                   next frame jumps back to a recorded walking pose, where the figure would
                   otherwise stand, or glide, as a statue for good. Checked every quarter window
                   once an agent has a whole window since its last (re-)seed. On by default: the
                   shipped model freezes at a few corners of the descriptor space, all at
                   valence 0 (``bench_stability.py --watchdog``: 59 re-seeds at 7 of the 80
                   corners in 2 minutes, none at the other 73). The stability check
                   (``walknet.evaluation.check_stability``: ``walknet eval``,
                   bench_stability.py, bench_generation.py) turns it off, since it measures
                   whether the model itself freezes.
    freeze_rad:    liveliness below which the body counts as frozen: the mean, over the
                   body-joint rotations, of each one's standard deviation over the window, in
                   radians (``walknet.evaluation.window_liveliness``). 0.012 is the eval's own
                   frozen line on the shipped corpus: a quarter of the 5th percentile of recorded
                   2 s windows (0.049 rad).
    """

    n_gibbs: int = 1
    sample_hidden: bool = True
    runaway_rms: float = 8.0
    runaway_abs: float = 100.0
    foot_lock: bool = False
    lock: FootLockConfig = field(default_factory=FootLockConfig)
    bound_gains: bool = True
    hold_coupling: bool = True
    freeze_s: float = 2.0
    freeze_rad: float = 0.012

    def __post_init__(self):
        if not isinstance(self.n_gibbs, int) or isinstance(self.n_gibbs, bool) or self.n_gibbs < 0:
            raise ValueError(f"GeneratorConfig.n_gibbs must be an integer >= 0, "
                             f"got {self.n_gibbs!r}")
        if isinstance(self.lock, dict):
            self.lock = FootLockConfig(**self.lock)
        if not isinstance(self.lock, FootLockConfig):
            raise ValueError(f"GeneratorConfig.lock must be a FootLockConfig, got {self.lock!r}")
        for name in ("runaway_rms", "runaway_abs", "freeze_rad"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"GeneratorConfig.{name} must be positive, got {v!r}")
        if not (math.isfinite(self.freeze_s) and self.freeze_s >= 0):
            raise ValueError(f"GeneratorConfig.freeze_s must be >= 0 seconds (0: no watchdog), "
                             f"got {self.freeze_s!r}")

    def to_dict(self) -> dict:
        return asdict(self)


# --- counter-based random numbers ----------------------------------------------------------------

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser, elementwise over uint64 (wrapping arithmetic)."""
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def uniforms(seeds: np.ndarray, frames: np.ndarray, count: int) -> np.ndarray:
    """(n, B, count) float32 in [0, 1): a pure function of (seed, frame index, position), so any
    agent's stream is reproducible on its own and any block of frames can be drawn at once.

    seeds: (n,) uint64; frames: (B,) uint64 frame indices.
    """
    seeds = np.asarray(seeds, dtype=np.uint64)
    frames = np.asarray(frames, dtype=np.uint64)
    key = _mix(_mix(seeds * _GOLDEN + np.uint64(1))[:, None] + frames[None] * _GOLDEN)
    x = _mix(key[..., None] + np.arange(1, count + 1, dtype=np.uint64) * _GOLDEN)
    return (x >> np.uint64(40)).astype(np.float32) * np.float32(1.0 / (1 << 24))


# --- the conditional step, two equivalent ways ----------------------------------------------------


class _Factored:
    """The FCRBM's own factored products, batched over agents with different descriptors: one
    (n, N*D) @ (N*D, 2F) product for both past projections."""

    def __init__(self, model, U: torch.Tensor, gains):
        self.m = model
        self.F = model.config.n_factors
        self.U = U  # torch.cat([Au, Bu], dim=1), built once per generator
        self.g = gains

    def biases(self, past: torch.Tensor):
        g, m, F = self.g, self.m, self.F
        proj = past @ self.U
        return (g.a_z + (proj[:, :F] * g.gA) @ m.Av.T, g.b_z + (proj[:, F:] * g.gB) @ m.Bh.T)

    def hidden_input(self, v, b_hat):
        return b_hat + ((v @ self.m.Wv) * self.g.gW) @ self.m.Wh.T

    def visible_mean(self, h, a_hat):
        return a_hat + ((h @ self.m.Wh) * self.g.gW) @ self.m.Wv.T


class _CollapseBasis:
    """For one agent, the factored products multiplied out into plain matrices: past -> visible
    and hidden biases (N*D, D+H) and visible -> hidden (D, H), a quarter of the factored form's
    memory traffic per frame. Every gain is linear in z, so each such matrix is a z-weighted sum
    of K fixed ones; these are built once here, and a new descriptor costs one weighted sum."""

    def __init__(self, model):
        m = model
        K, D = m.config.n_context, m.config.n_visible
        past = torch.cat([torch.einsum("uf,kf,df->kud", m.Au, m.Az, m.Av),
                          torch.einsum("uf,kf,hf->kuh", m.Bu, m.Bz, m.Bh)], dim=2)
        self.shape = past.shape[1:]
        self.past = past.reshape(K, -1).contiguous()
        self.bias0 = torch.cat([m.a, m.b])[None]
        self.bias = torch.cat([m.Pa, m.Pb], dim=1)
        W = torch.einsum("df,kf,hf->kdh", m.Wv, m.Wz, m.Wh)
        self.W_shape = W.shape[1:]
        self.W = W.reshape(K, -1).contiguous()
        self.D = D


class _Collapsed:
    """The collapsed products for one descriptor z (1, K)."""

    def __init__(self, basis: _CollapseBasis, z: torch.Tensor):
        self.D = basis.D
        self.past = (z @ basis.past).reshape(basis.shape)
        self.bias = basis.bias0 + z @ basis.bias
        self.W = (z @ basis.W).reshape(basis.W_shape)
        self.WT = self.W.T.contiguous()

    def biases(self, past: torch.Tensor):
        ab = torch.addmm(self.bias, past, self.past)
        return ab[:, :self.D], ab[:, self.D:]

    def hidden_input(self, v, b_hat):
        return torch.addmm(b_hat, v, self.W)

    def visible_mean(self, h, a_hat):
        return torch.addmm(a_hat, h, self.WT)


# --- generators ----------------------------------------------------------------------------------


def _load(checkpoint) -> Checkpoint:
    if isinstance(checkpoint, Checkpoint):
        return checkpoint
    return Checkpoint.load(checkpoint)


class BatchGenerator:
    """Many walking agents advanced together, each with its own descriptor, seed and root path.

    checkpoint:  a Checkpoint or a path to one.
    n_agents:    how many.
    rng:         an int (agent i uses seed rng + i) or one seed per agent.
    seed_window: None (the checkpoint's neutral window), a (n_past, D) or (n_agents, n_past, D)
                 normalised window, or a Motion on the checkpoint's skeleton (its last frames).
    config:      GeneratorConfig.

    A single agent uses the collapsed form of the products (see ``_CollapseBasis``), many agents the
    factored one; the two agree to float32 rounding.
    """

    def __init__(self, checkpoint, n_agents: int, rng: int | Sequence[int] = 0, seed_window=None,
                 config: GeneratorConfig | None = None):
        self.checkpoint = _load(checkpoint)
        if not isinstance(n_agents, int) or isinstance(n_agents, bool) or n_agents < 1:
            raise ValueError(f"n_agents must be a positive integer, got {n_agents!r}")
        self.n_agents = n_agents
        self.config = config or GeneratorConfig()
        ck = self.checkpoint
        self.spec = ck.spec
        self.table = ck.table
        self._n_past, self._dim = ck.fcrbm.n_past, ck.fcrbm.n_visible
        self._seeds = self._agent_seeds(rng)
        model = ck.model().eval()
        model.requires_grad_(False)
        self._model = model
        with torch.inference_mode():
            self._basis = _CollapseBasis(model) if n_agents == 1 else None
            self._U = torch.cat([model.Au, model.Bu], dim=1).contiguous()
        self._bounds = ck.gain_bounds if self.config.bound_gains else None
        self._hold = self.table.label_affect_hold() if self.config.hold_coupling else None
        self._neutral = torch.from_numpy(ck.neutral_window.astype(np.float32))
        # The freeze watchdog's columns: body-joint rotations (not the root's), and their scale
        # in radians per normalised unit.
        self._lively = self.spec.body_rotation_features
        self._lively_rad = np.asarray(self.spec.std, dtype=np.float64)[self._lively]
        self._freeze_w = (max(2, int(round(self.config.freeze_s * self.fps)))
                          if self.config.freeze_s and len(self._lively) else 0)
        self._initial_window, self._starts, self._continues = self._seed(seed_window)
        self._planted = None
        self.reset()

    # --- public API -----------------------------------------------------------------------------

    @property
    def skeleton(self):
        return self.checkpoint.skeleton

    @property
    def fps(self) -> float:
        return float(self.spec.fps)

    @property
    def states(self) -> list[RootState]:
        """Each agent's current root state on the floor."""
        return self._decoder.states

    @property
    def window(self) -> np.ndarray:
        """(n_agents, n_past, D) a copy of the agents' normalised past windows, oldest first."""
        return self._window().numpy().copy()

    def reset(self) -> None:
        """Back to the seed windows and start states: the same seeds replay the same walk."""
        # The window lives twice in a (n, 2N, D) ring so that it is always one contiguous slice.
        w = self._initial_window
        self._buf = torch.cat([w, w], dim=1).contiguous()
        self._pos = 0
        self._decoder = BatchPoseDecoder(self.spec, self._starts, first=not self._continues,
                                         lock=self._new_lock())
        self._frame = 0  # frames generated since the seed (all agents step together)
        self._noise = (-1, None)  # (block index, (n, B, G*H) uniforms) for the hidden samples
        self._last: list[Descriptor | None] = [None] * self.n_agents
        self._z = np.zeros((self.n_agents, self.table.size), dtype=np.float32)
        self._context = None
        self.bounded = np.zeros(self.n_agents, dtype=int)
        self.reseeds = 0
        self.reseeds_per_agent = np.zeros(self.n_agents, dtype=int)
        self.freezes = 0      # re-seeds by the freeze watchdog (also counted in reseeds)
        W = self._freeze_w
        self._live = np.zeros((self.n_agents, W, len(self._lively)), dtype=np.float32)
        self._live_age = np.zeros(self.n_agents, dtype=int)   # frames since the last (re-)seed

    def step(self, descriptors: Sequence[Descriptor], clamp: bool = False) -> list[Pose]:
        """Advance every agent one frame under its descriptor; returns one Pose per agent."""
        if len(descriptors) != self.n_agents:
            raise ValueError(f"expected {self.n_agents} descriptors, got {len(descriptors)}")
        self._update_context(descriptors, clamp)
        x, reseeded = self._recover(self._predict(self._window(), self._frame))
        self._push(x)
        if self._freeze_w:
            reseeded = reseeded + self._frozen(x, reseeded)
        for i in reseeded:
            self._set_window(i, self._neutral)
            if self._decoder.lock is not None:
                self._decoder.lock.forget(i)
        self._frame += 1
        raw = self.spec.decode(x.numpy().astype(np.float64))
        return self._decoder.step(raw)

    @property
    def foot_lock(self) -> bool:
        """Whether the foot lock is on (see ``GeneratorConfig.foot_lock``)."""
        return self._decoder.lock is not None

    def set_foot_lock(self, on: bool) -> None:
        """Turn the foot lock on or off from the next frame on; the walk continues where it is
        (a lock switched on holds nothing until each foot's next frame)."""
        if bool(on) != self.foot_lock:
            self.config = replace(self.config, foot_lock=bool(on))
            self._decoder.lock = self._new_lock()

    # --- internals ------------------------------------------------------------------------------

    def _new_lock(self) -> FootLock | None:
        if not self.config.foot_lock:
            return None
        if self._planted is None:
            self._planted = self._planted_heights()
        return FootLock(self.skeleton, self._planted, self.fps, self.n_agents, self.config.lock)

    def _window(self) -> torch.Tensor:
        return self._buf[:, self._pos:self._pos + self._n_past]

    def _push(self, x: torch.Tensor) -> None:
        N = self._n_past
        self._buf[:, self._pos] = x
        self._buf[:, self._pos + N] = x
        self._pos = (self._pos + 1) % N

    def _set_window(self, i: int, w: torch.Tensor) -> None:
        N = self._n_past
        idx = (self._pos + torch.arange(N)) % N
        self._buf[i, idx] = w
        self._buf[i, idx + N] = w

    def _planted_heights(self) -> np.ndarray:
        """The foot points' planted heights in the checkpoint's neutral window (a recorded
        walk), for the foot lock."""
        raw = self.spec.decode(self._neutral.numpy().astype(np.float64))
        walk = raw_to_motion(raw, self.skeleton, RootState(0.0, 0.0, 0.0), self.fps)
        return planted_heights(walk.world_positions()[:, foot_point_joints(self.skeleton), 1])

    def _agent_seeds(self, rng) -> np.ndarray:
        if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
            seeds = [int(rng) + i for i in range(self.n_agents)]
        else:
            seeds = [int(s) for s in rng]
            if len(seeds) != self.n_agents:
                raise ValueError(f"expected {self.n_agents} seeds, got {len(seeds)}")
        if any(s < 0 for s in seeds):
            raise ValueError(f"seeds must be non-negative, got {seeds}")
        return np.array(seeds, dtype=np.uint64)

    def _seed(self, seed_window):
        """Initial (n_agents, n_past, D) window, each agent's start RootState, and whether those
        states continue a walk already decoded (a seed Motion) rather than start one."""
        n, N, D = self.n_agents, self._n_past, self._dim
        origin = [RootState(0.0, 0.0, 0.0)] * n
        if seed_window is None:
            return self._neutral.expand(n, N, D).clone(), origin, False
        if isinstance(seed_window, Motion):
            return self._seed_from_motion(seed_window)
        w = np.asarray(seed_window, dtype=np.float32)
        if w.shape == (N, D):
            w = np.broadcast_to(w, (n, N, D))
        if w.shape != (n, N, D):
            raise CheckpointMismatch(
                f"seed window has shape {w.shape}; this checkpoint needs ({N}, {D}) or ({n}, {N}, "
                f"{D}) normalised frames (features fingerprint "
                f"{self.checkpoint.feature_fingerprint})")
        if not np.all(np.isfinite(w)):
            raise ValueError("seed window holds NaN or infinite values")
        return torch.from_numpy(np.array(w, dtype=np.float32)), origin, False

    def _seed_from_motion(self, motion: Motion):
        ck = self.checkpoint
        check_skeleton(ck.skeleton, motion.skeleton, "the seed motion")
        raw, start, columns = motion_to_raw(motion, fps=self.fps)
        if list(columns) != list(self.spec.columns):
            raise CheckpointMismatch("the seed motion's feature columns differ from the "
                                     f"checkpoint's (features fingerprint "
                                     f"{ck.feature_fingerprint})")
        if len(raw) < self._n_past:
            raise ValueError(f"the seed motion has {len(raw)} frames at {self.fps:g} fps; the "
                             f"model needs at least {self._n_past}")
        x = self.spec.encode(raw)[-self._n_past:].astype(np.float32)
        # Walk a decoder through the take so the generated walk continues from where it ends.
        dec = PoseDecoder(self.spec, start)
        for r in raw:
            dec.step(r)
        window = torch.from_numpy(x).expand(self.n_agents, *x.shape).clone()
        return window, [dec.state] * self.n_agents, True

    def _update_context(self, descriptors, clamp: bool) -> None:
        changed = self._context is None
        for i, d in enumerate(descriptors):
            # Compared with a copy, not the caller's object, so an edit in place is noticed.
            if self._last[i] is not None and d == self._last[i]:
                continue
            if not isinstance(d, Descriptor):
                raise TypeError(f"agent {i}: expected a Descriptor, got {type(d).__name__}")
            self._z[i] = d.validated(self.table, clamp=clamp).to_vector(self.table)
            self._last[i] = copy.deepcopy(d)
            changed = True
        if changed:
            with torch.inference_mode():
                z = torch.from_numpy(self._z)
                gains, moved, held = generation_gains(self._model, z, self._bounds,
                                                      self._hold)
                if self._bounds is not None:
                    self.bounded = moved.numpy().astype(int)
                # Held gains are no longer linear in z: the collapsed form cannot express them.
                if self._basis is not None and not self.bounded.any() and not held:
                    self._context = _Collapsed(self._basis, z)
                else:
                    self._context = _Factored(self._model, self._U, gains)

    @torch.inference_mode()
    def _predict(self, window: torch.Tensor, frame: int) -> torch.Tensor:
        """(n, N, D) windows -> (n, D) next normalised frames, frame ``frame`` of the stream."""
        c = self._context
        n = window.shape[0]
        a_hat, b_hat = c.biases(window.reshape(n, -1))
        v = window[:, -1]
        G, sample = self.config.n_gibbs, self.config.sample_hidden
        if G and sample:
            u = self._uniforms(frame).reshape(n, G, -1)
        for g in range(G):
            ph = torch.sigmoid(c.hidden_input(v, b_hat))
            h = (u[:, g] < ph).to(v.dtype) if sample else ph
            v = c.visible_mean(h, a_hat)
        return c.visible_mean(torch.sigmoid(c.hidden_input(v, b_hat)), a_hat)

    def _uniforms(self, frame: int) -> torch.Tensor:
        """(n, G*H) uniforms of one frame, drawn a block of frames at a time (same numbers)."""
        count = self.config.n_gibbs * self._model.config.n_hidden
        B = max(1, min(32, 65536 // (self.n_agents * count)))
        block, cached = self._noise
        if block != frame // B:
            block = frame // B
            cached = torch.from_numpy(uniforms(self._seeds, np.arange(block * B, block * B + B),
                                               count))
            self._noise = (block, cached)
        return cached[:, frame % B]

    def _frozen(self, x: torch.Tensor, reseeded: list[int]) -> list[int]:
        """Record this frame for the freeze watchdog; return the agents (not already being
        re-seeded) whose body has not moved over the last window (GeneratorConfig.freeze_s)."""
        W = self._freeze_w
        self._live[:, self._frame % W] = x.numpy()[:, self._lively]
        self._live_age += 1
        if reseeded:
            self._live_age[reseeded] = 0
        if self._frame % max(1, W // 4):
            return []
        ready = np.flatnonzero(self._live_age >= W)
        if len(ready) == 0:
            return []
        live = window_liveliness(self._live[ready] * self._lively_rad)
        out = []
        for i, lv in zip(ready[live < self.config.freeze_rad].tolist(),
                         live[live < self.config.freeze_rad].tolist()):
            self.reseeds += 1
            self.freezes += 1
            self.reseeds_per_agent[i] += 1
            self._live_age[i] = 0
            log.warning("agent %d frame %d: the body has frozen (liveliness %.4f rad over %.1f s, "
                        "under %.4f); re-seeding from the neutral window (reseed %d)", i,
                        self._frame, lv, W / self.fps, self.config.freeze_rad, self.reseeds)
            out.append(i)
        return out

    def _recover(self, x: torch.Tensor) -> tuple[torch.Tensor, list[int]]:
        """Replace runaway agents' frames by the neutral window's last frame (NaN compares false,
        so one test catches both kinds); returns the frames and which agents to re-seed."""
        # In numpy: for one agent, five small torch reductions cost more than the test itself.
        xn = x.numpy()
        with np.errstate(over="ignore", invalid="ignore"):
            worst = np.abs(xn).max(axis=1)
            rms = np.sqrt(np.mean(np.square(xn), axis=1))
        # NaN compares false, so "not within" catches non-finite frames too.
        ok = (worst <= self.config.runaway_abs) & (rms <= self.config.runaway_rms)
        if ok.all():
            return x, []
        x = x.clone()
        reseeded = []
        for i in np.flatnonzero(~ok).tolist():
            w, r = float(worst[i]), float(rms[i])
            what = (f"a frame {r:.1f} std RMS from the mean (largest feature {w:.1f} std)"
                    if math.isfinite(w) and math.isfinite(r) else "a non-finite value")
            self.reseeds += 1
            self.reseeds_per_agent[i] += 1
            log.warning("agent %d frame %d: %s; re-seeding from the neutral window (reseed %d)",
                        i, self._frame, what, self.reseeds)
            # The emitted frame is the neutral window's last; the next continues from it.
            x[i] = self._neutral[-1]
            reseeded.append(i)
        return x, reseeded


class Generator:
    """One walking agent: ``step(descriptor) -> Pose`` at the checkpoint's frame rate.

    checkpoint:  a Checkpoint or a path (``walknet.checkpoint.default_checkpoint_path()`` for the
                 shipped one). seed_window: see BatchGenerator.
    rng:         the agent's seed: agent i of ``BatchGenerator(..., rng=s)`` walks like
                 ``Generator(..., rng=s + i)``, to float32 rounding.
    """

    def __init__(self, checkpoint, seed_window=None, rng: int = 0,
                 config: GeneratorConfig | None = None):
        self._batch = BatchGenerator(checkpoint, 1, [rng], seed_window, config)

    @property
    def checkpoint(self) -> Checkpoint:
        return self._batch.checkpoint

    @property
    def skeleton(self):
        return self._batch.skeleton

    @property
    def fps(self) -> float:
        return self._batch.fps

    @property
    def config(self) -> GeneratorConfig:
        return self._batch.config

    @property
    def reseeds(self) -> int:
        return self._batch.reseeds

    @property
    def freezes(self) -> int:
        """Those of the re-seeds that the freeze watchdog made (GeneratorConfig.freeze_s)."""
        return self._batch.freezes

    @property
    def foot_lock(self) -> bool:
        return self._batch.foot_lock

    def set_foot_lock(self, on: bool) -> None:
        """See :meth:`BatchGenerator.set_foot_lock`."""
        self._batch.set_foot_lock(on)

    @property
    def state(self) -> RootState:
        return self._batch.states[0]

    @property
    def window(self) -> np.ndarray:
        """(n_past, D) the normalised past window."""
        return self._batch.window[0]

    def reset(self) -> None:
        self._batch.reset()

    def step(self, descriptor: Descriptor | None = None, clamp: bool = False) -> Pose:
        """The next frame under ``descriptor`` (default: a neutral straight walk)."""
        return self._batch.step([descriptor if descriptor is not None else _DEFAULT], clamp)[0]

    def generate(self, descriptor: Descriptor | None, frames: int, clamp: bool = False) -> Motion:
        """``frames`` consecutive steps under one descriptor, as a Motion."""
        poses = [self.step(descriptor, clamp) for _ in range(frames)]
        return Motion.from_poses(poses, self.fps, source="walknet.Generator")


_DEFAULT = Descriptor()
