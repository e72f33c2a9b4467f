"""Free-running chains: what the model does left to itself, anywhere a user may ask, as a
training penalty.

Contrastive divergence fits one frame given a recorded past under the descriptors the corpus
has. The corpus labels valence and arousal 1-3 and holds only some combinations of affect,
signature, function and direction, while a user asks for anything in the request box (valence
and arousal in [0, 4], direction in [-1, 1], any signature and function mix). There, run on its
own output for minutes, the model drifts out of the data's joint ranges or settles into a frozen
pose: before this penalty, 0 of the 80 corners of the request box (valence and arousal 0 and 4,
direction +-1, each signature and function) and 1 of the 80 corners of even the labels' own range
(valence and arousal 1 and 3) stayed in range and moving for a minute; with it, the shipped model
keeps 62 of the box's corners so for 10 minutes (walknet/data/LICENSE-checkpoint.md).

A few persistent chains, each under a random descriptor of the request box, run on the model's
own output from one minibatch to the next, like persistent CD's fantasy particles, so they reach
the places the model drifts to. Each minibatch differentiates a short segment from where the
chains stand (the generator's own step: one Gibbs iteration, its hidden sample passed straight
through, and a mean-field pass) and penalises

- every feature beyond the range the training frames span (normalised units, a Huber hinge so a
  far-gone chain pulls with a bounded gradient), and
- liveliness (the body rotations' spread over the last past-and-segment frames) below the
  data's 5th percentile (a squared hinge relative to it: 1 for a figure that stands still).

It says nothing else about what the model should do there. A chain restarts from a random
recorded window under a fresh descriptor after ``life`` frames, or at once if it runs away.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F_nn

from walknet.descriptor import Descriptor, LabelTable
from walknet.evaluation import window_liveliness
from walknet.fcrbm import GainBounds, generation_gains

# How often request_box_descriptors puts a coordinate at an end of its range (and a mix at a pure
# signature or function).
_AT_END = 0.75

# A chain this far out (normalised units; recorded frames reach 16) restarts instead of pulling:
# from there its gradient says little about the model near the data.
_RUNAWAY = 50.0


@dataclass(frozen=True)
class Envelope:
    """What the data spans, in normalised features.

    lo, hi: (D,) each feature's minimum and maximum over the training frames (widened by a
    margin).
    lively: (L,) the features that are body-joint rotations (not the root's); radians: (L,)
    their normalisation scale, radians per normalised unit.
    span: frames over which liveliness is measured; live_floor: the 5th percentile, over
    recorded spans of that many frames, of their liveliness.

    Liveliness is the evaluation's (``walknet.evaluation.window_liveliness``) over a shorter
    window: the mean over the body-joint rotations of their standard deviation over the span, in
    radians. In radians, so that what counts is the big joints' motion; over a span, not frame
    to frame, so that sampling jitter around a frozen pose does not pass for walking.
    """

    lo: torch.Tensor
    hi: torch.Tensor
    lively: torch.Tensor
    radians: torch.Tensor
    span: int
    live_floor: float

    @classmethod
    def of(cls, frames: np.ndarray, spans: np.ndarray, spec, margin: float = 0.0) -> "Envelope":
        """frames (F, D) normalised by ``spec`` (a FeatureSpec); spans (M, S, D) recorded runs of
        S consecutive frames within a take; ``margin``: widen each feature's range by this
        fraction of it on both sides."""
        lively = spec.body_rotation_features
        if len(lively) == 0:
            raise ValueError("no body-joint rotation among the features: nothing to keep moving")
        if spans.ndim != 3 or len(spans) == 0 or spans.shape[1] < 2:
            raise ValueError(f"spans must be (M, S >= 2, D) with M > 0, got {spans.shape}")
        radians = np.asarray(spec.std, dtype=np.float32)[lively]
        live = window_liveliness(spans[..., lively] * radians)
        lo, hi = frames.min(0), frames.max(0)
        pad = margin * (hi - lo)
        return cls(torch.from_numpy(lo - pad), torch.from_numpy(hi + pad),
                   torch.from_numpy(lively), torch.from_numpy(radians), int(spans.shape[1]),
                   float(np.percentile(live, 5)))


def request_box_descriptors(table: LabelTable, n: int, rng: torch.Generator) -> np.ndarray:
    """(n, K) descriptor vectors drawn over the whole request box: valence and arousal in [0, 4]
    and direction in [-1, 1], each at one end of its range three times in four and uniform over
    it otherwise; signature and function each a pure one three times in four, else a uniform
    random mix.

    The ends are drawn that often because that is where the descriptor reaches furthest beyond
    the data, and a user steering a figure holds them (full turn, the most intense mood):
    uniform draws alone left the corners of the box rarely visited and unstable.
    """
    u = torch.rand((n, 3), generator=rng, dtype=torch.float64).numpy()
    end = torch.rand((n, 3), generator=rng, dtype=torch.float64).numpy() < _AT_END
    u = np.where(end, np.round(u), u)

    def weights(names):
        pure = torch.rand((n,), generator=rng, dtype=torch.float64).numpy() < _AT_END
        pick = torch.randint(len(names), (n,), generator=rng).numpy()
        mix = -np.log(torch.rand((n, len(names)), generator=rng, dtype=torch.float64).numpy()
                      + 1e-12)  # exponentials: a normalised row is a uniform Dirichlet draw
        w = np.where(pure[:, None], np.eye(len(names))[pick], mix / mix.sum(1, keepdims=True))
        return [dict(zip(names, row.tolist())) for row in w]

    sig, fun = weights(table.signatures), weights(table.functions)
    return np.stack([Descriptor(direction=2 * u[i, 2] - 1, valence=4 * u[i, 0],
                                arousal=4 * u[i, 1], signature=sig[i],
                                function=fun[i]).to_vector(table) for i in range(n)])


class FreeChains:
    """``count`` persistent chains: windows (C, N, D), descriptors (C, K), ages (C,) in frames.

    ``sample_window(n) -> (n, N, D)`` draws recorded windows to restart from (a TrainingData
    method); all randomness comes from the trainer's generator, so a resumed run repeats it.
    """

    def __init__(self, window: torch.Tensor, z: torch.Tensor, age: torch.Tensor,
                 bounds: GainBounds | None = None):
        self.window, self.z, self.age = window, z, age
        # The gain bounds the chains run under when they run as the generator does
        # (TrainConfig.free_as_generated), taken at each epoch's start; None: unbounded.
        self.bounds = bounds

    @classmethod
    def start(cls, count: int, life: int, table: LabelTable, sample_window,
              rng: torch.Generator) -> "FreeChains":
        window = sample_window(count)
        z = torch.from_numpy(request_box_descriptors(table, count, rng).astype(np.float32))
        # Staggered ages, so the chains do not all restart in the same minibatch.
        age = torch.randint(life, (count,), generator=rng)
        return cls(window, z, age)

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {"chains.window": self.window, "chains.z": self.z, "chains.age": self.age}
        if self.bounds is not None:
            out.update({f"chains.bounds.{k}": v for k, v in self.bounds.tensors().items()})
        return out

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> "FreeChains":
        b = {k[len("chains.bounds."):]: v.clone() for k, v in t.items()
             if k.startswith("chains.bounds.")}
        return cls(t["chains.window"].clone(), t["chains.z"].clone(), t["chains.age"].clone(),
                   GainBounds.from_tensors(b) if b else None)

    def _restart(self, which: torch.Tensor, table: LabelTable, sample_window, rng) -> None:
        rows = torch.nonzero(which).flatten()
        if len(rows) == 0:
            return
        self.window[rows] = sample_window(len(rows))
        self.z[rows] = torch.from_numpy(
            request_box_descriptors(table, len(rows), rng).astype(np.float32))
        self.age[rows] = 0

    def penalty(self, model, envelope: Envelope, steps: int, life: int, table: LabelTable,
                sample_window, rng: torch.Generator, hold: tuple | None = None,
                as_generated: bool = False) -> tuple[torch.Tensor, dict]:
        """Advance every chain ``steps`` frames and return the differentiable penalty (range
        term + stillness term, each a mean over chains) and its parts as floats.
        ``as_generated``: the chains step under the gains the generator would give their
        descriptors (:func:`walknet.fcrbm.generation_gains`: held within :attr:`bounds`, and
        with ``hold`` = (columns, lo, hi) the coupling held at the labels' affect), not the
        model's raw ones."""
        with torch.no_grad():
            gone = ~torch.isfinite(self.window).all(-1).all(-1) | (
                self.window.abs().amax((1, 2)) > _RUNAWAY)
            self._restart((self.age >= life) | gone, table, sample_window, rng)
        window = self.window
        frames = []
        gains = generation_gains(model, self.z, self.bounds, hold)[0] if as_generated else None
        for _ in range(steps):
            x = model.sampled_step(window, self.z, rng, straight_through=True, gains=gains)
            frames.append(x)
            window = torch.cat([window[:, 1:], x[:, None]], dim=1)
        X = torch.stack(frames, dim=1)                                   # (C, T, D)
        excess = F_nn.relu(X - envelope.hi) + F_nn.relu(envelope.lo - X)
        out = F_nn.huber_loss(excess, torch.zeros_like(excess), reduction="none").sum(-1).mean()
        recent = torch.cat([self.window, X], dim=1)[:, -envelope.span:, envelope.lively]
        # window_liveliness in torch, to differentiate it. torch's std is the sample one, sqrt(18/17)
        # = 1.03 times the population std the floor is measured with: kept, since the shipped
        # file was trained with it.
        live = (recent * envelope.radians).std(dim=1).mean(-1)   # (C,)
        still = (F_nn.relu(envelope.live_floor - live) / envelope.live_floor).pow(2).mean()
        self.window = window.detach()
        self.age += steps
        return out + still, {"out": float(out.detach()), "still": float(still.detach())}
