"""The descriptor that gates the FCRBM: what kind of walk to produce.

A :class:`LabelTable` fixes the layout of the descriptor vector ``z`` (K values)::

    [function weights..., signature weights..., valence, arousal, R, L]

* function weights (walk, run, ...) and signature weights (neutral, feminine, ...) each sum to 1;
* valence and arousal are on the paper's scale: 1 low, 2 neutral, 3 high in the training labels,
  any real value in [0, 4] when asking for a walk;
* ``R = (1 + direction) / 2`` and ``L = 1 - R``, with ``direction`` in [-1, 1] and positive meaning
  "turning to the subject's right" (see :func:`walknet.labels.direction_labels`).

A :class:`Descriptor` is the user-facing form of one ``z``; :meth:`Descriptor.validated` is the one
place where its ranges are checked, so the generator, the CLI and the corpus agree on them.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

VALENCE_RANGE = (0.0, 4.0)
AROUSAL_RANGE = (0.0, 4.0)
DIRECTION_RANGE = (-1.0, 1.0)
# The valence and arousal labels a model is trained on (the paper's 1, 2, 3): what lies beyond
# them in the request ranges above is extrapolation.
LABEL_AFFECT_RANGE = (1.0, 3.0)


def _check_names(kind: str, names) -> list[str]:
    if isinstance(names, str) or not hasattr(names, "__iter__"):
        raise ValueError(f"label table: {kind} must be a list of names, got {names!r}")
    names = list(names)
    if not names:
        raise ValueError(f"label table: {kind} must name at least one entry")
    for n in names:
        if not isinstance(n, str) or not n:
            raise ValueError(f"label table: {kind} names must be non-empty strings, got {n!r}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"label table: {kind} lists {dup} more than once")
    return names


@dataclass
class LabelTable:
    """The names behind the weight slots of ``z``; ``size`` is K."""

    functions: list[str] = field(default_factory=lambda: ["walk", "run"])
    signatures: list[str] = field(
        default_factory=lambda: ["neutral", "feminine", "masculine", "youthful", "elderly"])

    def __post_init__(self):
        self.functions = _check_names("functions", self.functions)
        self.signatures = _check_names("signatures", self.signatures)
        both = sorted(set(self.functions) & set(self.signatures))
        if both:
            raise ValueError(f"label table: {both} named both as a function and a signature")

    @classmethod
    def default(cls) -> "LabelTable":
        return cls()

    @property
    def size(self) -> int:
        return len(self.functions) + len(self.signatures) + 4

    @property
    def function_slice(self) -> slice:
        return slice(0, len(self.functions))

    @property
    def signature_slice(self) -> slice:
        a = len(self.functions)
        return slice(a, a + len(self.signatures))

    @property
    def valence_index(self) -> int:
        return self.size - 4

    @property
    def arousal_index(self) -> int:
        return self.size - 3

    def label_affect_hold(self) -> tuple[list[int], float, float]:
        """(columns, lo, hi): the valence and arousal columns and the labels' range
        (``LABEL_AFFECT_RANGE``), the ``hold`` that ``walknet.fcrbm.generation_gains`` takes to
        keep the coupling at the labels' affect."""
        return [self.valence_index, self.arousal_index], *LABEL_AFFECT_RANGE

    @property
    def direction_slice(self) -> slice:
        """The (R, L) pair."""
        return slice(self.size - 2, self.size)

    def column_names(self) -> list[str]:
        return ([f"function:{n}" for n in self.functions]
                + [f"signature:{n}" for n in self.signatures] + ["valence", "arousal", "R", "L"])

    def to_dict(self) -> dict:
        return {"functions": list(self.functions), "signatures": list(self.signatures)}

    @classmethod
    def from_dict(cls, d: dict) -> "LabelTable":
        if not isinstance(d, dict):
            raise ValueError(f"label table: expected a mapping, got {type(d).__name__}")
        unknown = sorted(set(d) - {"functions", "signatures"})
        if unknown:
            raise ValueError(f"label table: unknown keys {unknown}; "
                             "expected 'functions', 'signatures'")
        missing = sorted({"functions", "signatures"} - set(d))
        if missing:
            raise ValueError(f"label table: missing keys {missing}")
        return cls(functions=d["functions"], signatures=d["signatures"])


def direction_to_rl(direction):
    """(R, L) from direction in [-1, 1]: ``R = (1 + d) / 2``, ``L = 1 - R``.

    direction: scalar or (T,) -> (..., 2).
    """
    d = np.asarray(direction, dtype=float)
    r = 0.5 * (1.0 + d)
    return np.stack([r, 1.0 - r], axis=-1)


def rl_to_direction(r: float, l: float) -> float:
    """Inverse of :func:`direction_to_rl`; an unnormalised pair is read by its balance R - L over
    R + L (so a generator that drifted to R + L != 1 still gets its intended turn)."""
    total = r + l
    if not math.isfinite(total) or total <= 0:
        raise ValueError(f"descriptor vector: R={r} and L={l} must be finite with a positive sum")
    return (r - l) / total


def _weights(kind: str, w) -> dict[str, float]:
    if isinstance(w, str):
        return {w: 1.0}
    if not isinstance(w, dict):
        raise ValueError(f"descriptor {kind}: expected a name or a mapping name -> weight, "
                         f"got {w!r}")
    out = {}
    for k, v in w.items():
        try:
            out[str(k)] = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"descriptor {kind}: weight of {k!r} must be a number, "
                             f"got {v!r}") from None
    return out


@dataclass
class Descriptor:
    """One request: direction in [-1, 1] (positive turns right), valence and arousal in [0, 4],
    signature and function weights by name (normalised to sum 1 by :meth:`validated`).

    ``signature`` and ``function`` also accept a bare name, meaning weight 1 on it.
    """

    direction: float = 0.0
    valence: float = 2.0
    arousal: float = 2.0
    signature: dict[str, float] = field(default_factory=lambda: {"neutral": 1.0})
    function: dict[str, float] = field(default_factory=lambda: {"walk": 1.0})

    def __post_init__(self):
        self.signature = _weights("signature", self.signature)
        self.function = _weights("function", self.function)
        for name in ("direction", "valence", "arousal"):
            v = getattr(self, name)
            try:
                setattr(self, name, float(v))
            except (TypeError, ValueError):
                raise ValueError(f"descriptor {name} must be a number, got {v!r}") from None

    def validated(self, table: LabelTable, clamp: bool = False) -> "Descriptor":
        """A checked copy with weights normalised to sum 1.

        Raises ValueError naming the field for NaN or infinite values, unknown weight names, and
        weights that sum to zero; and, unless ``clamp``, for direction outside [-1, 1],
        valence/arousal outside [0, 4] and negative weights. With ``clamp`` those are clamped to
        the range (negative weights to 0), logged at debug level, since a UI slider or a
        scripted sweep that overshoots should still get a walk.
        """
        values = {}
        for name, (lo, hi) in (("direction", DIRECTION_RANGE), ("valence", VALENCE_RANGE),
                               ("arousal", AROUSAL_RANGE)):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"descriptor {name} must be finite, got {v}")
            if not lo <= v <= hi:
                if not clamp:
                    raise ValueError(f"descriptor {name}={v:g} is outside [{lo:g}, {hi:g}]")
                log.debug("descriptor %s=%g clamped to [%g, %g]", name, v, lo, hi)
                v = min(max(v, lo), hi)
            values[name] = v
        values["signature"] = self._normalised("signature", self.signature, table.signatures, clamp)
        values["function"] = self._normalised("function", self.function, table.functions, clamp)
        return Descriptor(**values)

    @staticmethod
    def _normalised(kind, weights, names, clamp) -> dict[str, float]:
        unknown = sorted(set(weights) - set(names))
        if unknown:
            raise ValueError(f"descriptor {kind}: unknown {unknown}; known are {names}")
        out = {}
        for k, v in weights.items():
            if not math.isfinite(v):
                raise ValueError(f"descriptor {kind}: weight of {k!r} must be finite, got {v}")
            if v < 0:
                if not clamp:
                    raise ValueError(f"descriptor {kind}: weight of {k!r} is negative ({v:g})")
                log.debug("descriptor %s weight of %r (%g) clamped to 0", kind, k, v)
                v = 0.0
            out[k] = v
        total = sum(out.values())
        if total <= 0:
            raise ValueError(f"descriptor {kind}: weights must have a positive sum, got {weights}")
        return {k: v / total for k, v in out.items() if v > 0}

    def to_vector(self, table: LabelTable) -> np.ndarray:
        """(K,) float64 in the table's layout; validates first (no clamping)."""
        d = self.validated(table)
        z = np.zeros(table.size)
        for k, v in d.function.items():
            z[table.functions.index(k)] = v
        off = table.signature_slice.start
        for k, v in d.signature.items():
            z[off + table.signatures.index(k)] = v
        z[table.valence_index] = d.valence
        z[table.arousal_index] = d.arousal
        z[table.direction_slice] = direction_to_rl(d.direction)
        return z

    @classmethod
    def from_vector(cls, z, table: LabelTable) -> "Descriptor":
        """The descriptor of a (K,) vector (weights renormalised), validated against the table."""
        z = np.asarray(z, dtype=float)
        if z.shape != (table.size,):
            raise ValueError(f"descriptor vector: expected shape ({table.size},), got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError("descriptor vector contains NaN or infinite values")
        f = {n: float(w) for n, w in zip(table.functions, z[table.function_slice]) if w != 0}
        s = {n: float(w) for n, w in zip(table.signatures, z[table.signature_slice]) if w != 0}
        r, l = z[table.direction_slice]
        return cls(direction=rl_to_direction(float(r), float(l)),
                   valence=float(z[table.valence_index]), arousal=float(z[table.arousal_index]),
                   signature=s, function=f).validated(table)

    def to_dict(self) -> dict:
        return {"direction": self.direction, "valence": self.valence, "arousal": self.arousal,
                "signature": dict(self.signature), "function": dict(self.function)}

    @classmethod
    def from_dict(cls, d: dict) -> "Descriptor":
        if not isinstance(d, dict):
            raise ValueError(f"descriptor: expected a mapping, got {type(d).__name__}")
        allowed = {"direction", "valence", "arousal", "signature", "function"}
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise ValueError(f"descriptor: unknown keys {unknown}; "
                             f"expected some of {sorted(allowed)}")
        return cls(**d)
