"""The Factored Conditional RBM (Taylor & Hinton 2009) as WalkNet (Alemi & Pasquier 2017) uses it.

Units: real-valued visible units v (D,) for the current frame (Gaussian, unit variance, since the
features are normalised), binary hidden units h (H,), the concatenated past N frames u (N*D,) as
conditioning, and a context vector z (K,) -- the descriptor in LabelTable layout -- that gates every
interaction through its own factor weights (the paper's Figure 3b):

    visible-hidden:  sum_f (v . Wv_f) (h . Wh_f) (z . Wz_f)
    past-visible:    a_hat = a + z Pa + sum_f Av_f (u . Au_f) (z . Az_f)
    past-hidden:     b_hat = b + z Pb + sum_f Bh_f (u . Bu_f) (z . Bz_f)

Energy:  E(v, h | u, z) = 1/2 |v - a_hat|^2 - b_hat . h - sum_f (v . Wv_f)(h . Wh_f)(z . Wz_f)

so p(h_j = 1 | v) = sigmoid(b_hat_j + sum_f Wh_jf (v . Wv_f) gW_f) and
p(v | h) = Normal(a_hat + sum_f Wv_f (h . Wh_f) gW_f, I), with gW = z Wz the factor gains.

Training uses contrastive divergence: the CD-k gradient is the gradient of the free-energy gap
F(v_data) - F(v_k) with the negative sample v_k held fixed, which autograd differentiates exactly
(hidden units summed out on both phases, as in Taylor's code).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from itertools import product
from typing import NamedTuple

import torch
import torch.nn.functional as F_nn
from torch import nn

# The parameter names in the order they are saved; the factor matrices of each interaction are
# grouped so that a checkpoint reads like the equations above.
PARAMETER_NAMES = ("Wv", "Wh", "Wz", "Au", "Av", "Az", "Bu", "Bh", "Bz", "a", "b", "Pa", "Pb")
BIASES = ("a", "b", "Pa", "Pb")
# Factor matrices that project an input (v, u or z) onto the factors; the others map factors out.
INPUT_SIDE = ("Wv", "Wz", "Au", "Az", "Bu", "Bz")


@dataclass
class FCRBMConfig:
    """Architecture; the defaults are the paper's (150 hidden units, 400 factors, 12 past frames).

    n_visible: D, features per frame.   n_context: K, the descriptor size (LabelTable.size).
    init_std:  standard deviation of the initial output-side factor weights (Wh, Av, Bh; Taylor's
               code starts every factor matrix at 0.01).
    input_gain: the input-side factor weights (Wv, Wz, Au, Az, Bu, Bz) start at
               Normal(0, input_gain / sqrt(fan_in)), so each factor's projections of v, u and z
               start at unit scale. A three-way weight's gradient is the product of the other
               two's projections: with every matrix at 0.01 it is ~1e-4 and the hidden units stay
               at p = 0.5 for the hundred-odd epochs a CPU budget allows (measured on Bandai);
               0 restores Taylor's all-0.01 start.
    """

    n_visible: int
    n_context: int
    n_hidden: int = 150
    n_factors: int = 400
    n_past: int = 12
    init_std: float = 0.01
    input_gain: float = 1.0

    def __post_init__(self):
        for name in ("n_visible", "n_context", "n_hidden", "n_factors", "n_past"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"FCRBMConfig.{name} must be a positive integer, got {v!r}")
        if not (self.init_std > 0 and math.isfinite(self.init_std)):
            raise ValueError(f"FCRBMConfig.init_std must be positive, got {self.init_std!r}")
        if not (self.input_gain >= 0 and math.isfinite(self.input_gain)):
            raise ValueError(f"FCRBMConfig.input_gain must be >= 0, got {self.input_gain!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FCRBMConfig":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of every parameter by name."""
        D, K, H, F, U = self.n_visible, self.n_context, self.n_hidden, self.n_factors, \
            self.n_past * self.n_visible
        return {"Wv": (D, F), "Wh": (H, F), "Wz": (K, F),
                "Au": (U, F), "Av": (D, F), "Az": (K, F),
                "Bu": (U, F), "Bh": (H, F), "Bz": (K, F),
                "a": (D,), "b": (H,), "Pa": (K, D), "Pb": (K, H)}


class Conditioning(NamedTuple):
    """What the past and the context fix for one batch: the dynamic biases and factor gains.

    a_hat: (B, D)  visible biases.   b_hat: (B, H)  hidden biases.
    gW:    (B, F)  the context's gain on each visible-hidden factor.
    """

    a_hat: torch.Tensor
    b_hat: torch.Tensor
    gW: torch.Tensor


class Gains(NamedTuple):
    """The context-only part of the conditioning, cached by the generator while z is unchanged.

    gW, gA, gB: (B, F) factor gains; a_z: (B, D), b_z: (B, H) context-gated static biases.
    """

    gW: torch.Tensor
    gA: torch.Tensor
    gB: torch.Tensor
    a_z: torch.Tensor
    b_z: torch.Tensor


class FCRBM(nn.Module):
    """The model's parameters and its conditional distributions (float32 torch tensors)."""

    def __init__(self, config: FCRBMConfig, generator: torch.Generator | None = None,
                 random_init: bool = True):
        """Biases start at zero, factor weights as FCRBMConfig describes, drawn from ``generator``
        (all zero when not ``random_init``, for loading)."""
        super().__init__()
        self.config = config
        for name, shape in config.shapes().items():
            if name in BIASES or not random_init:
                init = torch.zeros(shape)
            else:
                std = config.init_std
                if name in INPUT_SIDE and config.input_gain > 0:
                    std = config.input_gain / math.sqrt(shape[0])
                init = torch.randn(shape, generator=generator) * std
            self.register_parameter(name, nn.Parameter(init))

    # --- conditioning -------------------------------------------------------------------------

    def gains(self, z: torch.Tensor) -> Gains:
        """Context gains for z (B, K)."""
        return Gains(z @ self.Wz, z @ self.Az, z @ self.Bz,
                     self.a + z @ self.Pa, self.b + z @ self.Pb)

    def condition(self, past: torch.Tensor, gains: Gains) -> Conditioning:
        """Dynamic biases for past (B, N*D) flattened oldest frame first, under ``gains``."""
        a_hat = gains.a_z + ((past @ self.Au) * gains.gA) @ self.Av.T
        b_hat = gains.b_z + ((past @ self.Bu) * gains.gB) @ self.Bh.T
        return Conditioning(a_hat, b_hat, gains.gW)

    def conditioning(self, past: torch.Tensor, z: torch.Tensor,
                     gains: Gains | None = None) -> Conditioning:
        """past (B, N, D) or (B, N*D), z (B, K) -> Conditioning; ``gains``: z's gains as given
        (:func:`generation_gains`) instead of ``self.gains(z)``."""
        return self.condition(past.reshape(past.shape[0], -1),
                              self.gains(z) if gains is None else gains)

    # --- conditionals -------------------------------------------------------------------------

    def hidden_input(self, v: torch.Tensor, c: Conditioning) -> torch.Tensor:
        """(B, D) visible -> (B, H) hidden pre-activations."""
        return c.b_hat + ((v @ self.Wv) * c.gW) @ self.Wh.T

    def visible_mean(self, h: torch.Tensor, c: Conditioning) -> torch.Tensor:
        """(B, H) hidden states or probabilities -> (B, D) mean of p(v | h)."""
        return c.a_hat + ((h @ self.Wh) * c.gW) @ self.Wv.T

    def sampled_step(self, past: torch.Tensor, z: torch.Tensor, generator: torch.Generator,
                     straight_through: bool = False, gains: Gains | None = None) -> torch.Tensor:
        """The generator's default step for training-side rollouts: past (B, N, D), z (B, K) ->
        the next frame (B, D) after one Gibbs iteration with sampled hidden units and a mean-field
        pass (``GeneratorConfig(n_gibbs=1)``; the generator itself runs a cached, faster form).
        ``straight_through``: the sample forward, the probabilities' gradient backward.
        ``gains``: as :meth:`conditioning`'s."""
        c = self.conditioning(past, z, gains)
        ph = torch.sigmoid(self.hidden_input(past[:, -1], c))
        h = (torch.rand(ph.shape, generator=generator) < ph).to(ph.dtype)
        if straight_through:
            h = ph + (h - ph).detach()
        v = self.visible_mean(h, c)
        return self.visible_mean(torch.sigmoid(self.hidden_input(v, c)), c)

    def free_energy(self, v: torch.Tensor, c: Conditioning) -> torch.Tensor:
        """(B, D) -> (B,) free energy F(v) = 1/2 |v - a_hat|^2 - sum_j softplus(hidden input_j)."""
        return 0.5 * ((v - c.a_hat) ** 2).sum(-1) - F_nn.softplus(self.hidden_input(v, c)).sum(-1)

    def gibbs_chain(self, v: torch.Tensor, c: Conditioning, k: int, generator: torch.Generator,
                    sample_visible: bool = False) -> torch.Tensor:
        """k steps of block Gibbs sampling from v (B, D); the hidden units are sampled, the visible
        units are sampled too when ``sample_visible`` or else set to their mean (Taylor's choice for
        the negative phase of training, which lowers the gradient's variance)."""
        for _ in range(k):
            ph = torch.sigmoid(self.hidden_input(v, c))
            h = (torch.rand(ph.shape, generator=generator) < ph).to(v.dtype)
            v = self.visible_mean(h, c)
            if sample_visible:
                v = v + torch.randn(v.shape, generator=generator)
        return v

    def cd_loss(self, v: torch.Tensor, past: torch.Tensor, z: torch.Tensor, k: int,
                generator: torch.Generator, sample_visible: bool = False):
        """The CD-k surrogate: mean(F(v) - F(v_k)); its gradient is the CD-k estimate of
        -d log p(v | u, z) / d theta. Returns (loss, v_k) with v_k the detached reconstruction."""
        c = self.conditioning(past, z)
        with torch.no_grad():
            v_k = self.gibbs_chain(v, Conditioning(*(t.detach() for t in c)), k, generator,
                                   sample_visible)
        loss = (self.free_energy(v, c) - self.free_energy(v_k, c)).mean()
        return loss, v_k

    # --- exact quantities for tiny models ----------------------------------------------------

    def exact_log_prob(self, v: torch.Tensor, past: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """log p(v | u, z) (B,) by summing over all 2^H hidden states; for testing tiny models.

        With M = Wv diag(gW) Wh^T, integrating v out of exp(-E) in closed form gives
        log Z = D/2 log(2 pi) + logsumexp_h [b_hat.h + a_hat^T M h + |M h|^2 / 2].
        """
        H, D = self.config.n_hidden, self.config.n_visible
        if H > 16:
            raise ValueError(f"exact_log_prob enumerates 2^H hidden states; H={H} is too many")
        c = self.conditioning(past, z)
        hs = torch.tensor(list(product((0.0, 1.0), repeat=H)), dtype=v.dtype)  # (2^H, H)
        M = torch.einsum("df,bf,hf->bdh", self.Wv, c.gW, self.Wh)  # (B, D, H)
        Mh = torch.einsum("bdh,sh->bsd", M, hs)  # (B, 2^H, D)
        scores = hs @ c.b_hat.T  # (2^H, B)
        scores = scores.T + (c.a_hat[:, None, :] * Mh).sum(-1) + 0.5 * (Mh ** 2).sum(-1)
        log_z = 0.5 * D * math.log(2 * math.pi) + torch.logsumexp(scores, dim=1)
        return -self.free_energy(v, c) - log_z

    # --- (de)serialisation --------------------------------------------------------------------

    def tensors(self) -> dict[str, torch.Tensor]:
        """Parameters by name: float32 copies (what a checkpoint stores; later training leaves
        them alone)."""
        return {n: getattr(self, n).detach().to(torch.float32, copy=True).contiguous()
                for n in PARAMETER_NAMES}

    @classmethod
    def from_tensors(cls, config: FCRBMConfig, tensors: dict[str, torch.Tensor]) -> "FCRBM":
        """Rebuild from ``tensors()``; every name must be present with its configured shape."""
        check_parameters(config, tensors)
        model = cls(config, random_init=False)
        with torch.no_grad():
            for name in PARAMETER_NAMES:
                getattr(model, name).copy_(tensors[name].to(torch.float32))
        return model


class GainBounds(NamedTuple):
    """The range each context gain took over the training contexts: ``lo`` and ``hi`` are Gains of
    (F,), (F,), (F,), (D,), (H,) tensors (no batch axis), ``lo <= hi`` entrywise.

    Every gain is linear in z, so a descriptor beyond the training labels (valence or arousal 0 or
    4, or a combination no take has) drives some factors harder than training ever did; held
    within these bounds, a factor still follows the descriptor until it reaches the largest value
    training gave it (``GeneratorConfig.bound_gains``, whose docstring gives what that measured).
    """

    lo: Gains
    hi: Gains

    @classmethod
    def of(cls, model: "FCRBM", z: torch.Tensor) -> "GainBounds":
        """Bounds over the contexts z (n, K) (for example every distinct training descriptor)."""
        if z.ndim != 2 or z.shape[0] == 0 or z.shape[1] != model.config.n_context:
            raise ValueError(f"gain bounds need contexts of shape (n, {model.config.n_context}), "
                             f"got {tuple(z.shape)}")
        lo = hi = None
        with torch.no_grad():
            # In chunks: Bandai has 104,776 distinct training descriptors, 0.6 GB of gains at once.
            for chunk in z.to(torch.float32).split(8192):
                g = model.gains(chunk)
                a, b = [t.min(0).values for t in g], [t.max(0).values for t in g]
                lo = a if lo is None else [torch.minimum(x, y) for x, y in zip(lo, a)]
                hi = b if hi is None else [torch.maximum(x, y) for x, y in zip(hi, b)]
        return cls(Gains(*lo), Gains(*hi))

    def check(self, config: FCRBMConfig) -> None:
        """Raise ValueError unless the shapes fit ``config`` and lo <= hi, all finite."""
        F, D, H = config.n_factors, config.n_visible, config.n_hidden
        for name, n, lo, hi in zip(Gains._fields, (F, F, F, D, H), self.lo, self.hi):
            if tuple(lo.shape) != (n,) or tuple(hi.shape) != (n,):
                raise ValueError(f"gain bounds {name!r} have shapes {tuple(lo.shape)} and "
                                 f"{tuple(hi.shape)}, the config needs ({n},)")
            if not (torch.isfinite(lo).all() and torch.isfinite(hi).all() and (lo <= hi).all()):
                raise ValueError(f"gain bounds {name!r} must be finite with lo <= hi")

    def apply(self, g: Gains) -> tuple[Gains, torch.Tensor]:
        """Gains (B, ...) held within the bounds, and (B,) how many entries of each row moved."""
        held = Gains(*(torch.minimum(torch.maximum(t, lo), hi)
                       for t, lo, hi in zip(g, self.lo, self.hi)))
        moved = sum((a != b).sum(-1) for a, b in zip(g, held))
        return held, moved

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f"{side}.{name}": t.detach().to(torch.float32).contiguous()
                for side, gains in (("lo", self.lo), ("hi", self.hi))
                for name, t in zip(Gains._fields, gains)}

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> "GainBounds":
        return cls(*(Gains(*(tensors[f"{side}.{name}"] for name in Gains._fields))
                     for side in ("lo", "hi")))


# The gains generation_gains takes at the labels' affect when asked to hold the coupling: the
# visible-hidden factor gains and the static biases (GeneratorConfig.hold_coupling).
HELD_GAINS = ("gW", "a_z", "b_z")


def generation_gains(model: "FCRBM", z: torch.Tensor, bounds: GainBounds | None = None,
                     hold: tuple[list[int], float, float] | None = None
                     ) -> tuple[Gains, torch.Tensor, bool]:
    """The context gains a generator runs under for z (B, K): ``model.gains(z)``, each held
    within ``bounds`` (None: not), and with ``hold`` = (columns, lo, hi) the ``HELD_GAINS``
    taken at z with those columns (valence and arousal) clamped to [lo, hi], bounded likewise.
    Returns (gains, (B,) how many entries the bounds moved per row, whether the hold changed
    any row). Differentiable in the weights (a training penalty runs it too), except through
    the entries the bounds hold, whose gradient is zero."""
    gains = model.gains(z)
    moved = torch.zeros(z.shape[0], dtype=torch.long)
    if bounds is not None:
        gains, moved = bounds.apply(gains)
    if hold is None:
        return gains, moved, False
    columns, lo, hi = hold
    zh = z.clone()
    zh[:, columns] = zh[:, columns].clamp(lo, hi)
    if not bool((zh != z).any()):
        return gains, moved, False
    at_labels = model.gains(zh)
    if bounds is not None:
        at_labels, _ = bounds.apply(at_labels)
    return gains._replace(**{g: getattr(at_labels, g) for g in HELD_GAINS}), moved, True


def check_parameters(config: FCRBMConfig, tensors: dict[str, torch.Tensor]) -> None:
    """Raise ValueError unless ``tensors`` holds every parameter, finite, in its configured
    shape."""
    for name, shape in config.shapes().items():
        if name not in tensors:
            raise ValueError(f"the FCRBM parameters lack {name!r}")
        t = tensors[name]
        if tuple(t.shape) != shape:
            raise ValueError(f"FCRBM parameter {name!r} has shape {tuple(t.shape)}, the config "
                             f"needs {shape}")
        if not torch.isfinite(t).all():
            raise ValueError(f"FCRBM parameter {name!r} holds NaN or infinite values")
