"""Training the FCRBM by contrastive divergence, resumably and reproducibly.

Minibatch CD-k with momentum and weight decay (Taylor & Hinton 2009), written out by hand so that
its whole state is three explicit things: the parameters, one momentum buffer per parameter and
the sampling RNG. The trainer saves that state into the checkpoint after every epoch and when
interrupted (Ctrl-C), so ``resume`` continues exactly where it stopped: the minibatch order of an
epoch is a pure function of (seed, epoch), and the same seed on the same number of threads gives
the same weights whether or not the run was interrupted.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import platform
import signal
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from walknet.bvh import Skeleton
from walknet.checkpoint import (Checkpoint, CheckpointError, CheckpointMismatch, check_features,
                                check_skeleton)
from walknet.descriptor import Descriptor, LabelTable
from walknet.fcrbm import FCRBM, FCRBMConfig, GainBounds, PARAMETER_NAMES
from walknet.features import FeatureSpec
from walknet.freerun import Envelope, FreeChains

log = logging.getLogger(__name__)

# Weight decay pulls on the interaction weights only, never on the biases (Hinton's guide).
_DECAYED = tuple(n for n in PARAMETER_NAMES if n not in ("a", "b", "Pa", "Pb"))


@dataclass
class TrainConfig:
    """CD training hyper-parameters.

    Defaults follow Taylor & Hinton's FCRBM code (CD-1, minibatches of 100, learning rate 1e-3,
    momentum 0.5 for the first epochs then 0.9, weight decay 2e-4) and WalkNet's 3000 epochs.
    ``final_learning_rate`` (None = constant) decays the rate with a half cosine over the epochs,
    which lets a short budget start higher and still settle. ``past_noise`` adds Gaussian noise of
    that many standard deviations to the conditioning frames (not to the frame being modelled):
    the model then learns to pull a slightly wrong past back towards the data, which is what a
    generator feeding on its own output needs (0 = Taylor's plain conditioning).
    ``affect_jitter`` adds uniform noise in [-j, j] to each window's valence and arousal labels:
    the corpus labels only 1, 2 and 3, while a user asks for anything in [0, 4], so jitter makes
    the model see the values between and just beyond the labels (0 = the labels as they are).
    ``balance_affect`` reweights which windows an epoch visits by their (valence, arousal) zone:
    each window is drawn with probability proportional to (frames of its zone)^-b, with
    replacement, as many draws as there are windows. On Bandai the neutral zone holds 70% of the
    frames and each valence-1 or valence-3 style under 1%, so the plain order (b = 0) teaches the
    context gating of those styles from a few hundred minibatch rows; b = 1 visits every zone
    equally, b = 0.5 in between.
    ``rollout_steps`` (r > 0) trains on the model's own output, as a generator will feed it:
    for a ``rollout_fraction`` of each minibatch's windows, the last r frames of the past are
    replaced by what the model itself generates from the r frames before them (one sampled Gibbs
    step and a mean-field pass, the generator's default), and the frame to model stays the
    recorded one. This is Venkatraman et al.'s "data as demonstrator" (AAAI 2015) applied to the
    conditioning: the model learns to steer a drifting past back to the data instead of
    compounding its error, which past noise teaches only for isotropic, unstructured errors.
    Windows too close to their take's start keep the recorded past.
    ``free_weight`` (w > 0) adds the free-running penalty of :mod:`walknet.freerun`, times w, to
    every minibatch's loss: ``free_chains`` persistent chains under random descriptors of the
    whole request box run on the model's own output, ``free_steps`` frames per minibatch, each
    restarting from a recorded window after ``free_life`` frames, and are penalised for leaving
    the data's feature ranges (widened by ``free_margin`` of each range on both sides, room for
    a descriptor beyond the labels to exaggerate) and for standing still.
    ``free_as_generated`` runs those chains under the gains the generator gives their
    descriptors by default (``GeneratorConfig.bound_gains`` and ``hold_coupling``: every gain
    held within the range the training descriptors give it under the weights at the epoch's
    start, the coupling held at the labels' affect), so the penalty meets the dynamics a user
    gets instead of the unbounded ones. Measured (five epochs from the shipped file, weight 3):
    66 of the 80 corners stable for 10 minutes against 72 for the same fine-tuning without it,
    so off by default (walknet/data/LICENSE-checkpoint.md, "Further fine-tunings").
    """

    epochs: int = 3000
    batch_size: int = 100
    learning_rate: float = 1e-3
    final_learning_rate: float | None = None
    momentum: float = 0.9
    initial_momentum: float = 0.5
    momentum_epochs: int = 5
    weight_decay: float = 2e-4
    cd_k: int = 1
    past_noise: float = 0.0
    affect_jitter: float = 0.0
    balance_affect: float = 0.0
    rollout_steps: int = 0
    rollout_fraction: float = 0.5
    free_weight: float = 0.0
    free_chains: int = 32
    free_steps: int = 6
    free_life: int = 300
    free_margin: float = 0.0
    free_as_generated: bool = False
    seed: int = 0
    threads: int = 1

    def __post_init__(self):
        for name in ("epochs", "batch_size", "cd_k", "threads", "free_chains", "free_steps",
                     "free_life"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"TrainConfig.{name} must be a positive integer, got {v!r}")
        for name in ("learning_rate", "final_learning_rate"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"TrainConfig.{name} must be positive, got {v!r}")
        for name in ("momentum", "initial_momentum"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ValueError(f"TrainConfig.{name} must be in [0, 1), got {v!r}")
        if not (math.isfinite(self.past_noise) and self.past_noise >= 0):
            raise ValueError(f"TrainConfig.past_noise must be >= 0, got {self.past_noise!r}")
        if not (math.isfinite(self.affect_jitter) and self.affect_jitter >= 0):
            raise ValueError(f"TrainConfig.affect_jitter must be >= 0, got {self.affect_jitter!r}")
        if not (math.isfinite(self.balance_affect) and 0 <= self.balance_affect <= 1):
            raise ValueError(f"TrainConfig.balance_affect must be in [0, 1], got "
                             f"{self.balance_affect!r}")
        if not isinstance(self.rollout_steps, int) or isinstance(self.rollout_steps, bool) \
                or self.rollout_steps < 0:
            raise ValueError(f"TrainConfig.rollout_steps must be an integer >= 0, got "
                             f"{self.rollout_steps!r}")
        if not (math.isfinite(self.rollout_fraction) and 0 < self.rollout_fraction <= 1):
            raise ValueError(f"TrainConfig.rollout_fraction must be in (0, 1], got "
                             f"{self.rollout_fraction!r}")
        for name in ("free_weight", "free_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {v!r}")
        if not isinstance(self.free_as_generated, bool):
            raise ValueError(f"TrainConfig.free_as_generated must be True or False, got "
                             f"{self.free_as_generated!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"TrainConfig.seed must be a non-negative integer, got {self.seed!r}")

    def learning_rate_at(self, epoch: int) -> float:
        if self.final_learning_rate is None or self.epochs == 1:
            return self.learning_rate
        t = epoch / (self.epochs - 1)
        lo, hi = self.final_learning_rate, self.learning_rate
        return lo + 0.5 * (hi - lo) * (1 + math.cos(math.pi * t))

    def momentum_at(self, epoch: int) -> float:
        return self.initial_momentum if epoch < self.momentum_epochs else self.momentum

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class TrainingData:
    """Training frames and where the windows are (Corpus.window_index), without copying windows.

    frames:  (F, D) float32 normalised features of all takes end to end.
    z:       (F, K) float32 per-frame descriptor vectors (LabelTable layout).
    current: (N,) int64: window i is past frames[current[i]-n_past : current[i]] (oldest first),
             visible frame frames[current[i]], context z[current[i]].
    record:  JSON-able description of the takes (Corpus.record()); summary: Corpus.summary().
    """

    frames: np.ndarray
    z: np.ndarray
    current: np.ndarray
    n_past: int
    skeleton: Skeleton
    spec: FeatureSpec
    table: LabelTable
    record: dict
    summary: dict | None = None

    def __post_init__(self):
        self.frames = np.ascontiguousarray(self.frames, dtype=np.float32)
        self.z = np.ascontiguousarray(self.z, dtype=np.float32)
        self.current = np.ascontiguousarray(self.current, dtype=np.int64)
        if self.frames.ndim != 2 or self.z.ndim != 2 or self.current.ndim != 1:
            raise ValueError("training data: frames must be (F, D), z (F, K), current (N,)")
        if len(self.z) != len(self.frames):
            raise ValueError(f"training data: {len(self.frames)} frames but {len(self.z)} "
                             "descriptors")
        if len(self.current) == 0:
            raise ValueError("training data: no windows (are the takes longer than n_past frames?)")
        if self.current.min() < self.n_past or self.current.max() >= len(self.frames):
            raise ValueError(f"training data: window ends must lie in [{self.n_past}, "
                             f"{len(self.frames)})")
        D = self.spec.num_features
        if self.frames.shape[1] != D:
            raise ValueError(f"training data: frames have {self.frames.shape[1]} features, the "
                             f"feature spec {D}")
        if self.z.shape[1] != self.table.size:
            raise ValueError(f"training data: descriptors have {self.z.shape[1]} entries, the "
                             f"label table {self.table.size}")
        for name in ("frames", "z"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"training data: {name} holds NaN or infinite values")
        self._runs = _run_lengths(len(self.frames), self.current)

    @classmethod
    def from_corpus(cls, corpus, n_past: int = 12) -> "TrainingData":
        frames, z, current = corpus.window_index(n_past=n_past)
        return cls(frames, z, current, n_past, corpus.skeleton, corpus.spec, corpus.table,
                   corpus.record(), corpus.summary())

    @property
    def num_windows(self) -> int:
        return int(len(self.current))

    def batch(self, idx: np.ndarray):
        """Windows ``idx`` as tensors: past (B, n_past*D), current (B, D), z (B, K)."""
        ends = self.current[idx]
        past = self.frames[ends[:, None] + np.arange(-self.n_past, 0)[None]]
        return (torch.from_numpy(past.reshape(len(idx), -1)), torch.from_numpy(self.frames[ends]),
                torch.from_numpy(self.z[ends]))

    def rollout_batch(self, idx: np.ndarray, steps: int):
        """Windows ``idx`` with ``steps`` frames more of recorded past: frames (B, n_past+steps, D)
        ending just before each window's current frame, their descriptors (B, steps, K) for the
        last ``steps`` of them, and which windows have that much past in their own take (B,)."""
        ends = self.current[idx]
        ok = self._runs[ends] > steps
        # Windows without that much past read their own recorded window (unused by the caller).
        starts = np.where(ok, ends - steps, ends)
        last = len(self.frames) - 1
        seq = self.frames[np.minimum(starts[:, None] + np.arange(-self.n_past, steps)[None], last)]
        z = self.z[np.minimum(starts[:, None] + np.arange(steps)[None], last)]
        return torch.from_numpy(seq), torch.from_numpy(z), torch.from_numpy(ok)

    def sample_windows(self, n: int, rng: torch.Generator) -> torch.Tensor:
        """(n, n_past, D) recorded pasts of n windows drawn uniformly with ``rng``."""
        idx = torch.randint(len(self.current), (n,), generator=rng).numpy()
        return self.batch(idx)[0].reshape(n, self.n_past, -1)

    def spans(self, length: int, limit: int = 20000) -> np.ndarray:
        """(M, length, D) runs of ``length`` consecutive frames within one take, ending at up to
        ``limit`` window ends spread evenly over the data."""
        ends = self.current[self._runs[self.current] >= length - self.n_past]
        if len(ends) == 0:
            raise ValueError(f"no take holds {length} consecutive frames")
        ends = ends[np.linspace(0, len(ends) - 1, min(limit, len(ends))).astype(int)]
        return self.frames[ends[:, None] + np.arange(1 - length, 1)[None]]

    def fingerprint(self) -> str:
        """A hash of the record and of every frame, descriptor and window position, to refuse
        resuming on other data."""
        h = hashlib.sha1()
        h.update(json.dumps(self.record, sort_keys=True, default=str).encode())
        h.update(str((self.n_past, self.frames.shape)).encode())
        for a in (self.frames, self.z, self.current):
            h.update(a.tobytes())
        return h.hexdigest()[:16]

    def contexts(self) -> np.ndarray:
        """(n, K) the distinct descriptors the windows are trained under (their current frames').
        """
        return np.unique(self.z[self.current], axis=0)

    def neutral_window(self) -> np.ndarray:
        """(n_past, D): a real window from the takes nearest the default descriptor (a straight,
        neutral walk), the one closest to their mean; a generator's neutral start."""
        target = Descriptor().to_vector(self.table).astype(np.float32)
        dist = np.linalg.norm(self.z[self.current] - target, axis=1)
        near = np.flatnonzero(dist <= dist.min() + 0.1)
        flat = self.batch(near)[0].numpy()
        best = near[int(np.argmin(np.linalg.norm(flat - flat.mean(0), axis=1)))]
        return flat[list(near).index(best)].reshape(self.n_past, -1).copy()


@dataclass
class _State:
    """The trainer's resumable position."""

    epoch: int = 0             # the epoch in progress
    batch: int = 0             # the next minibatch of that epoch
    err_sum: float = 0.0       # reconstruction error summed over this epoch's batches so far
    history: list | None = None  # mean reconstruction error per finished epoch
    wall_time_s: float = 0.0
    lr_scale: float = 1.0      # halved at each divergence recovery
    recoveries: list | None = None  # [epoch, batch] where training diverged and was rolled back
    free_sums: dict = field(default_factory=dict)      # free-running penalty parts, this epoch
    free_history: list = field(default_factory=list)   # their means per finished epoch
    init: dict | None = None   # the record of the checkpoint a fine-tuning started from

    def to_dict(self) -> dict:
        return asdict(self)


def _run_lengths(n_frames: int, current: np.ndarray) -> np.ndarray:
    """(F,) how many consecutive window ends finish at each frame (0 where none does): a window
    whose run is longer than r has r earlier windows in its own take, since a take boundary
    breaks the run for n_past frames."""
    is_end = np.zeros(n_frames, bool)
    is_end[current] = True
    count = np.cumsum(is_end)
    return count - np.maximum.accumulate(np.where(is_end, 0, count))


def permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    """The minibatch order of one epoch: a function of (seed, epoch) only, so a resumed run
    repeats it."""
    return np.random.default_rng([seed, epoch]).permutation(n)


def zone_weights(zones: np.ndarray, balance: float) -> np.ndarray:
    """(N,) sampling probabilities of windows whose zone labels are ``zones`` (N, ...): each
    proportional to (windows in its zone)^-balance, summing to 1."""
    _, inverse, counts = np.unique(zones, axis=0, return_inverse=True, return_counts=True)
    w = counts[inverse.reshape(-1)].astype(float) ** -float(balance)
    return w / w.sum()


def epoch_order(seed: int, epoch: int, weights: np.ndarray | None, n: int) -> np.ndarray:
    """The windows of one epoch: a permutation, or ``n`` draws with replacement by ``weights``;
    a function of (seed, epoch) either way."""
    if weights is None:
        return permutation(seed, epoch, n)
    return np.random.default_rng([seed, epoch, 1]).choice(n, size=n, replace=True, p=weights)


def train(data: TrainingData, out, config: TrainConfig = TrainConfig(),
          model_config: FCRBMConfig | None = None, progress: bool = True,
          on_batch: Callable[[int, int, float], None] | None = None,
          init: Checkpoint | None = None) -> Checkpoint:
    """Train a new FCRBM on ``data`` and save it to ``out`` (after every epoch, and on Ctrl-C with
    the state needed by :func:`resume`). Returns the final checkpoint.

    model_config defaults to the paper's architecture sized for the data. ``on_batch(epoch, batch,
    recon_error)`` is called after each minibatch (progress hooks and tests). ``init``: start from
    this checkpoint's weights instead of random ones (fine-tuning; its skeleton, features, label
    table and architecture must be the data's, and its record is kept in the new one's as
    ``init``); the momenta start at zero.
    """
    if init is not None:
        check_skeleton(init.skeleton, data.skeleton, "the training data")
        check_features(init.spec, data.spec, "the training data")
        if init.table.to_dict() != data.table.to_dict():
            raise CheckpointMismatch(f"--init checkpoint has label table {init.table.to_dict()}, "
                                     f"the data {data.table.to_dict()}")
        if model_config is not None and model_config != init.fcrbm:
            raise CheckpointMismatch(f"--init checkpoint has architecture "
                                     f"{init.fcrbm.to_dict()}, asked for "
                                     f"{model_config.to_dict()}")
        model_config = init.fcrbm
    if model_config is None:
        model_config = FCRBMConfig(n_visible=data.spec.num_features, n_context=data.table.size,
                                   n_past=data.n_past)
    if (model_config.n_visible, model_config.n_context, model_config.n_past) != \
            (data.spec.num_features, data.table.size, data.n_past):
        raise ValueError(f"model config (D={model_config.n_visible}, K={model_config.n_context}, "
                         f"N={model_config.n_past}) does not fit the data "
                         f"(D={data.spec.num_features}, K={data.table.size}, N={data.n_past})")
    torch.set_num_threads(config.threads)
    model = FCRBM(model_config, torch.Generator().manual_seed(config.seed)) if init is None \
        else init.model()
    momenta = {n: torch.zeros_like(p) for n, p in model.named_parameters()}
    rng = torch.Generator().manual_seed(config.seed + 1)
    chains = None
    if config.free_weight:
        chains = FreeChains.start(config.free_chains, config.free_life, data.table,
                                  lambda n: data.sample_windows(n, rng), rng)
    state = _State(history=[], init=None if init is None else _init_record(init))
    return _run(model, momenta, rng, state, data, Path(out), config, progress, on_batch, chains)


def _init_record(init: Checkpoint) -> dict:
    """What a fine-tuned checkpoint keeps of the one it started from."""
    r = init.record or {}
    return {k: r.get(k) for k in ("epochs", "config", "wall_time_s", "final_recon_error",
                                  "takes", "windows", "init")}


def with_gain_bounds(checkpoint: Checkpoint, data: TrainingData) -> Checkpoint:
    """``checkpoint`` with the gain bounds of ``data``'s training contexts (what ``train`` writes;
    for files saved before checkpoints carried them). ``data`` must be the data it was trained
    on: its skeleton and feature layout are checked, its descriptors cannot be."""
    check_skeleton(checkpoint.skeleton, data.skeleton, "the training data")
    check_features(checkpoint.spec, data.spec, "the training data")
    bounds = GainBounds.of(checkpoint.model(), torch.from_numpy(data.contexts()))
    return replace(checkpoint, gain_bounds=bounds)


def resume(data: TrainingData, out, epochs: int | None = None, progress: bool = True,
           on_batch: Callable[[int, int, float], None] | None = None) -> Checkpoint:
    """Continue the training saved in ``out`` on the same data, optionally to a new epoch count."""
    out = Path(out)
    ckpt = Checkpoint.load(out)
    if ckpt.train_state is None:
        raise CheckpointError(f"{out}: holds no training state to resume (a shipped or stripped "
                              "checkpoint); train a new model instead")
    check_skeleton(ckpt.skeleton, data.skeleton, "the training data")
    check_features(ckpt.spec, data.spec, "the training data")
    saved = ckpt.train_state
    fp = data.fingerprint()
    if saved["data_fingerprint"] != fp:
        raise CheckpointMismatch(
            f"{out} was trained on other data: its data fingerprint is {saved['data_fingerprint']}"
            f" ({saved['n_windows']} windows), this corpus has {fp} ({data.num_windows} windows)")
    config = TrainConfig.from_dict(saved["config"])
    if epochs is not None:
        config = TrainConfig.from_dict({**config.to_dict(), "epochs": epochs})
    torch.set_num_threads(config.threads)
    model = ckpt.model()
    momenta = {n: ckpt.train_tensors[f"momentum.{n}"].clone() for n in PARAMETER_NAMES}
    rng = torch.Generator()
    rng.set_state(ckpt.train_tensors["rng"].clone())
    state = _State(**saved["position"])
    chains = None
    if config.free_weight:
        chains = FreeChains.from_tensors(ckpt.train_tensors)
    if state.epoch >= config.epochs:
        log.info("%s already finished %d epochs; nothing to do", out, state.epoch)
    return _run(model, momenta, rng, state, data, out, config, progress, on_batch, chains)


def _run(model: FCRBM, momenta, rng, state: _State, data: TrainingData, out: Path,
         config: TrainConfig, progress, on_batch, chains: FreeChains | None) -> Checkpoint:
    N = data.num_windows
    bs = config.batch_size
    n_batches = math.ceil(N / bs)
    params = dict(model.named_parameters())
    meta = {"data_fingerprint": data.fingerprint(), "n_windows": N, "config": config.to_dict()}
    neutral = data.neutral_window()
    contexts = torch.from_numpy(data.contexts())
    affect = [data.table.valence_index, data.table.arousal_index]
    weights = None if not config.balance_affect else zone_weights(
        data.z[data.current][:, affect], config.balance_affect)
    free = None  # model -> (penalty, parts), the free-running penalty of this run
    if chains is not None:
        envelope = Envelope.of(data.frames, data.spans(data.n_past + config.free_steps),
                                data.spec, config.free_margin)
        free = partial(chains.penalty, envelope=envelope, steps=config.free_steps,
                       life=config.free_life, table=data.table,
                       sample_window=lambda n: data.sample_windows(n, rng), rng=rng,
                       hold=data.table.label_affect_hold(),
                       as_generated=config.free_as_generated)

    def checkpoint(complete: bool) -> Checkpoint:
        record = _record(data, config, state, n_batches, complete)
        tensors = {f"momentum.{n}": m for n, m in momenta.items()}
        tensors["rng"] = rng.get_state()
        if chains is not None:
            tensors.update(chains.tensors())
        return Checkpoint(model.config, model.tensors(), data.skeleton, data.spec, data.table,
                          neutral, record, {**meta, "position": state.to_dict()}, tensors,
                          GainBounds.of(model, contexts))

    bar = tqdm(total=config.epochs * n_batches, initial=min(state.epoch * n_batches + state.batch,
               config.epochs * n_batches), disable=not progress, unit="batch", dynamic_ncols=True)
    start = time.perf_counter() - state.wall_time_s
    mid_update = False  # True while parameters, momenta and position disagree
    if state.recoveries is None:
        state.recoveries = []
    try:
        with _DeferredInterrupt() as interrupt:
            while state.epoch < config.epochs:
                mom = config.momentum_at(state.epoch)
                order = epoch_order(config.seed, state.epoch, weights, N)
                bar.set_description(f"epoch {state.epoch + 1}/{config.epochs}")
                if free is not None and config.free_as_generated and (
                        state.batch == 0 or chains.bounds is None):
                    # A resumed epoch keeps the bounds it started with (saved with the chains).
                    chains.bounds = GainBounds.of(model, contexts)
                rollback = _snapshot(params, momenta, rng, state)
                while state.batch < n_batches:
                    lr = config.learning_rate_at(state.epoch) * state.lr_scale
                    idx = order[state.batch * bs:(state.batch + 1) * bs]
                    mid_update = True
                    try:
                        past, v, z = data.batch(idx)
                        if config.rollout_steps:
                            past = _rolled_past(model, rng, past, idx, data, config)
                        err, parts = _step(model, params, momenta, rng, past, v, z, config,
                                           lr, mom, affect, free)
                    except _Diverged as e:
                        _recover(e, rollback, params, momenta, rng, state, bar)
                        rollback = _snapshot(params, momenta, rng, state)
                        mid_update = False
                        continue
                    state.err_sum += err
                    for k, x in parts.items():
                        state.free_sums[k] = state.free_sums.get(k, 0.0) + x
                    state.batch += 1
                    mid_update = False
                    bar.update(1)
                    if state.batch % 20 == 0 or state.batch == n_batches:
                        bar.set_postfix(recon=f"{state.err_sum / state.batch:.4f}", lr=f"{lr:.2g}",
                                        **{k: f"{x / state.batch:.3f}"
                                           for k, x in state.free_sums.items()})
                    if on_batch is not None:
                        on_batch(state.epoch, state.batch, err)
                    if interrupt.requested:
                        raise KeyboardInterrupt
                state.history.append(state.err_sum / n_batches)
                epoch_free = {k: x / n_batches for k, x in state.free_sums.items()}
                if epoch_free:
                    state.free_history.append(epoch_free)
                state.epoch, state.batch, state.err_sum = state.epoch + 1, 0, 0.0
                state.free_sums = {}
                state.wall_time_s = time.perf_counter() - start
                checkpoint(state.epoch >= config.epochs).save(out)
                if not progress:
                    # Without the bar (CI logs, nohup runs) this line is the only sign of life
                    # in an hour-long training.
                    log.info("epoch %d/%d: reconstruction error %.4f%s, %.0f s; saved %s",
                             state.epoch, config.epochs, state.history[-1],
                             "".join(f", free {k} {x:.3f}" for k, x in epoch_free.items()),
                             state.wall_time_s, out)
    except KeyboardInterrupt:
        if mid_update:
            log.warning("stopped in the middle of an update: %s keeps the state saved at the end "
                        "of the last finished epoch", out)
        else:
            state.wall_time_s = time.perf_counter() - start
            checkpoint(False).save(out)
            log.warning("interrupted in epoch %d after batch %d: resumable state saved to %s "
                        "(continue with --resume)", state.epoch + 1, state.batch, out)
        raise
    finally:
        bar.close()
    return checkpoint(True)


class _DeferredInterrupt:
    """Turns the first Ctrl-C into a flag the loop checks between minibatches, so the saved state
    is never half an update; a second Ctrl-C interrupts at once (the previous file survives, since
    saves are atomic). Only the main thread can install signal handlers; elsewhere it does nothing.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("stopping after this minibatch (Ctrl-C again to stop at once)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


class TrainingDiverged(ValueError):
    """Training that kept diverging after its learning rate was halved several times."""


class _Diverged(Exception):
    pass


MAX_RECOVERIES = 6


def _snapshot(params, momenta, rng, state: _State):
    """What a divergence rolls back to: this epoch's start (or the resumed position)."""
    return ({n: p.detach().clone() for n, p in params.items()},
            {n: m.clone() for n, m in momenta.items()}, rng.get_state(), state.batch, state.err_sum,
            dict(state.free_sums))


def _recover(e: "_Diverged", rollback, params, momenta, rng, state: _State, bar):
    """Roll back to the snapshot and halve the learning rate: a documented, logged recovery that
    is recorded in the training record and is as reproducible as the rest of training."""
    where = [state.epoch, state.batch]
    if len(state.recoveries) >= MAX_RECOVERIES:
        raise TrainingDiverged(f"training diverged again in epoch {state.epoch + 1} ({e}) after "
                               f"{MAX_RECOVERIES} rollbacks; the last finished epoch stays saved. "
                               "Try a lower --lr") from None
    saved_p, saved_m, rng_state, batch, err_sum, free_sums = rollback
    with torch.no_grad():
        for n, p in params.items():
            p.copy_(saved_p[n])
            momenta[n].copy_(saved_m[n])
    rng.set_state(rng_state)
    bar.update(batch - state.batch)
    state.batch, state.err_sum, state.free_sums = batch, err_sum, dict(free_sums)
    state.lr_scale *= 0.5
    state.recoveries.append(where)
    log.warning("training diverged in epoch %d batch %d (%s): rolled back to batch %d of that "
                "epoch with the learning rate halved (now x%g)", where[0] + 1, where[1], e, batch,
                state.lr_scale)


@torch.no_grad()
def _rolled_past(model: FCRBM, rng, past: torch.Tensor, idx: np.ndarray, data: TrainingData,
                 config: TrainConfig) -> torch.Tensor:
    """``past`` (B, n_past*D) with the last ``rollout_steps`` frames of a ``rollout_fraction`` of
    its rows generated by the model (see TrainConfig)."""
    r, N = config.rollout_steps, data.n_past
    seq, z, ok = data.rollout_batch(idx, r)
    chosen = ok & (torch.rand(ok.shape, generator=rng) < config.rollout_fraction)
    rows = torch.nonzero(chosen).flatten()
    if len(rows) == 0:
        return past
    seq = seq[rows]   # advanced indexing: a copy, free to overwrite
    for s in range(r):
        seq[:, s + N] = model.sampled_step(seq[:, s:s + N], z[rows, s], rng)
    past = past.clone()
    past[rows] = seq[:, r:].reshape(len(rows), -1)
    return past


def _step(model: FCRBM, params, momenta, rng, past, v, z, config: TrainConfig, lr: float,
          momentum: float, affect: list[int], free=None) -> tuple[float, dict]:
    """One CD-k minibatch update; returns the mean squared reconstruction error per feature and
    the free-running penalty's parts ({} without it). ``affect``: the columns of z that hold
    valence and arousal (for ``affect_jitter``); ``free(model) -> (penalty, parts)``: the
    free-running penalty (:mod:`walknet.freerun`), added times ``config.free_weight``."""
    if config.past_noise:
        past = past + config.past_noise * torch.randn(past.shape, generator=rng)
    if config.affect_jitter:
        z = z.clone()
        noise = torch.rand((z.shape[0], len(affect)), generator=rng) * 2.0 - 1.0
        z[:, affect] += config.affect_jitter * noise
    loss, v_k = model.cd_loss(v, past, z, config.cd_k, rng)
    parts = {}
    if free is not None:
        penalty, parts = free(model)
        loss = loss + config.free_weight * penalty
    model.zero_grad(set_to_none=False)
    loss.backward()
    with torch.no_grad():
        for name, p in params.items():
            g = p.grad
            if config.weight_decay and name in _DECAYED:
                g = g + config.weight_decay * p
            m = momenta[name]
            m.mul_(momentum).add_(g, alpha=-lr)
            p.add_(m)
    err = float(((v - v_k) ** 2).mean())
    # A reconstruction error this far above the data's unit variance means the chain has blown up.
    if not (err < 1e3) or not all(torch.isfinite(p).all() for p in params.values()):
        raise _Diverged(f"reconstruction error {err:.3g}" if err == err else "non-finite weights")
    return err, parts


def _record(data: TrainingData, config: TrainConfig, state: _State, n_batches: int,
            complete: bool) -> dict:
    takes = data.record.get("takes") if isinstance(data.record, dict) else None
    hist = state.history or []
    return {
        "complete": complete,
        "epochs": state.epoch,
        "epochs_planned": config.epochs,
        "batches_per_epoch": n_batches,
        "windows": data.num_windows,
        "takes": len(takes) if isinstance(takes, list) else None,
        "frames": (data.summary or {}).get("frames"),
        "corpus": data.record,
        "summary": data.summary,
        "config": config.to_dict(),
        "wall_time_s": round(state.wall_time_s, 2),
        "final_recon_error": hist[-1] if hist else None,
        "lr_scale": state.lr_scale,
        "divergence_rollbacks": list(state.recoveries or []),
        "recon_error_per_epoch": [round(float(e), 6) for e in hist],
        "free_penalty_per_epoch": [{k: round(float(x), 6) for k, x in e.items()}
                                   for e in state.free_history],
        "init": state.init,
        "torch": torch.__version__,
        "threads": config.threads,
        "machine": platform.machine(),
    }
