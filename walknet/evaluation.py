"""What a trained WalkNet must show, measured: direction, affect, signature, recognisability,
stability.

Every check compares generated walks with the recorded corpus, through the gait features of
:mod:`walknet.gait`, and returns a :class:`Check` holding its numbers, its aim and whether the aim
was met. Nothing is hard-coded: the data's own orderings decide what the model must reproduce.

Generated walks come from :class:`walknet.generator.BatchGenerator`, all agents at once; each walk
drops its first ``warmup_s`` seconds, where the chain moves away from the neutral seed window.
Recorded takes are cut into clips of ``clip_s`` seconds (a take shorter than two clips is one
clip), and the generated walks the classifier sees are cut alike.

The checks:

* direction (the paper's Figure 5a): walks at several directions D; the mean turning rate must
  have the sign of D for every D != 0 and grow with |D| on each side (non-decreasing, within
  ``monotone_slack`` deg/s). Beside it: the data's turning rate per content and the slope of the
  turning rate over the direction label.
* affect orderings: for each gait feature the data's mean over the zones at high arousal (3) minus
  the mean over the zones at low arousal (1), and the same for valence, using the same zones for
  data and model; where the data's difference is a clear one (at least ``effect_size`` pooled
  standard deviations of the recorded clips), the generated walks must order the feature the same
  way.
* between: the unseen calm corner (valence 3, arousal 1) and in-between affects (1.5, 2.5) must
  give features between their neighbours' (:data:`BETWEEN`), and a 50/50 signature mix between the
  two pure signatures; "between" allows ``between_slack`` of the neighbours' gap plus two
  standard errors of the tested walk's mean over seeds.
* recognisability (in place of the paper's observer study): a standardised nearest-centroid
  classifier over gait features, trained on recorded clips, names the arousal level (1, 2, 3) of
  recorded clips of takes it was not trained on (leave one take out) and of generated walks
  trained on all recorded clips; balanced accuracy (mean recall over the levels) of both, and the
  same for valence. The aim: the generated rate is no more than ``recognition_margin`` below the
  held-out rate.
* stability: see :func:`check_stability`.
"""
from __future__ import annotations

import logging
import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from itertools import product
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from walknet.bvh import Motion
from walknet.checkpoint import Checkpoint, CheckpointMismatch
from walknet.descriptor import Descriptor, LabelTable
from walknet.features import raw_to_motion
from walknet.gait import FEATURES, UNITS, Gait, gait_features, gait_of_clips

log = logging.getLogger(__name__)

AFFECT_FEATURES = ("speed", "cadence", "stride", "head_height", "arm_swing")
CLASSIFIER_FEATURES = ("speed", "cadence", "stride", "head_height", "arm_swing", "lean", "bounce")
LEVELS = (1.0, 2.0, 3.0)
ZONES = tuple((v, a) for v in LEVELS for a in LEVELS)  # (valence, arousal)
CALM = (3.0, 1.0)
# tested (valence, arousal) -> its two neighbours
BETWEEN = {
    CALM: ((3.0, 2.0), (2.0, 1.0)),
    (2.0, 1.5): ((2.0, 1.0), (2.0, 2.0)),
    (2.0, 2.5): ((2.0, 2.0), (2.0, 3.0)),
    (1.5, 2.0): ((1.0, 2.0), (2.0, 2.0)),
    (2.5, 2.0): ((2.0, 2.0), (3.0, 2.0)),
}


@dataclass(frozen=True)
class EvalConfig:
    """How much to generate and how strictly to judge it.

    seconds, warmup_s, seeds: each generated walk's length, its discarded start, and how many
    walks (seeds) per descriptor. clip_s: clip length for the classifier. contents: the recorded
    walks the affect checks use (straight walks by default, like the generated ones).
    """

    seconds: float = 20.0
    warmup_s: float = 2.0
    seeds: int = 3
    clip_s: float = 4.0
    contents: tuple[str, ...] = ("walk",)
    directions: tuple[float, ...] = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)
    monotone_slack: float = 1.0
    effect_size: float = 0.3
    between_slack: float = 0.1
    recognition_margin: float = 0.15
    rng: int = 0

    def __post_init__(self):
        if not (self.seconds > self.warmup_s >= 0):
            raise ValueError(f"EvalConfig: need seconds > warmup_s >= 0, got {self.seconds}, "
                             f"{self.warmup_s}")
        if self.seconds - self.warmup_s < self.clip_s:
            raise ValueError(f"EvalConfig: a generated walk ({self.seconds - self.warmup_s:g} s "
                             f"after the warm-up) must hold at least one clip of {self.clip_s:g} s")
        if not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"EvalConfig.seeds must be a positive integer, got {self.seeds!r}")
        if any(not -1 <= d <= 1 for d in self.directions):
            raise ValueError(f"EvalConfig.directions must lie in [-1, 1], got {self.directions}")


@dataclass
class Check:
    """One verdict: ``passed`` is None where the data give nothing to compare with."""

    name: str
    aim: str
    passed: bool | None
    summary: str
    table: list[str] = field(default_factory=list)
    values: dict = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        return {True: "PASS", False: "MISS", None: "N/A"}[self.passed]

    def to_dict(self) -> dict:
        return {"name": self.name, "aim": self.aim, "passed": self.passed,
                "verdict": self.verdict, "summary": self.summary, "values": _jsonable(self.values)}

    def format(self) -> str:
        head = f"[{self.verdict}] {self.name}: {self.summary}\n       aim: {self.aim}"
        return "\n".join([head] + [f"       {line}" for line in self.table])


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# --------------------------------------------------------------------------------------------
# Gait features of many clips


@dataclass
class GaitSet:
    """Gait features of clips with their labels; row i is one clip.

    X: (n, len(FEATURES)) features in FEATURES order. valence, arousal, direction (mean label of
    the clip's frames): (n,). group: (n,) int, the take a clip comes from. signature, function,
    content: (n,) str.
    """

    X: np.ndarray
    valence: np.ndarray
    arousal: np.ndarray
    direction: np.ndarray
    group: np.ndarray
    signature: np.ndarray
    function: np.ndarray
    content: np.ndarray

    @classmethod
    def from_rows(cls, rows: list[dict]) -> "GaitSet":
        def col(k, dtype):
            return np.array([r[k] for r in rows], dtype=dtype)

        X = np.array([r["gait"].to_array() for r in rows], dtype=float).reshape(-1, len(FEATURES))
        return cls(X, col("valence", float), col("arousal", float), col("direction", float),
                   col("group", int), col("signature", object), col("function", object),
                   col("content", object))

    def __len__(self) -> int:
        return int(self.X.shape[0])

    def where(self, mask) -> "GaitSet":
        mask = np.asarray(mask, dtype=bool)
        return GaitSet(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    def column(self, name: str) -> np.ndarray:
        return self.X[:, FEATURES.index(name)]

    def matrix(self, names: Sequence[str]) -> np.ndarray:
        return self.X[:, [FEATURES.index(n) for n in names]]

    def complete(self, names: Sequence[str]) -> "GaitSet":
        """Only the clips whose features ``names`` are all finite (others logged)."""
        ok = np.all(np.isfinite(self.matrix(names)), axis=1)
        if not ok.all():
            log.info("gait: %d of %d clips without a cadence (fewer than 3 steps) left out",
                     int((~ok).sum()), len(ok))
        return self.where(ok)


def recorded_gait(corpus, clip_s: float) -> GaitSet:
    """Gait features of every take of ``corpus`` (a :class:`walknet.corpus.Corpus`), in clips."""
    rows = []
    for g, take in enumerate(corpus.takes):
        motion = raw_to_motion(take.raw, corpus.skeleton, take.start, corpus.fps)
        n = int(round(clip_s * corpus.fps))
        for k, gait in enumerate(gait_of_clips(motion, clip_s)):
            a = k * n
            rows.append(dict(gait=gait, valence=take.valence, arousal=take.arousal,
                             direction=float(take.direction[a:a + n].mean()), group=g,
                             signature=take.signature, function=take.function,
                             content=take.content))
    if not rows:
        raise ValueError(f"no take of the corpus is long enough for one clip of {clip_s:g} s")
    return GaitSet.from_rows(rows)


def affect_walks(gs: GaitSet, contents: Sequence[str]) -> GaitSet:
    """Recorded neutral-signature walks of the given contents, with every feature present."""
    mask = (gs.function == "walk") & (gs.signature == "neutral") & np.isin(gs.content,
                                                                           list(contents))
    return gs.where(mask).complete(CLASSIFIER_FEATURES)


# --------------------------------------------------------------------------------------------
# Generated walks


@contextmanager
def _reseeds_counted_not_logged():
    """The generator logs every re-seed; a long rollout of many agents would print thousands of
    lines that the checks count and report anyway, so its warnings are held back meanwhile."""
    logger = logging.getLogger("walknet.generator")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def generate_schedule(checkpoint, schedule: Callable[[int], Sequence[Descriptor]],
                      n_agents: int, frames: int, rng: int = 0, config=None,
                      progress: bool = False) -> list[Motion]:
    """One walk per agent of one BatchGenerator over ``frames`` frames, agent i under
    ``schedule(t)[i]`` at frame t (agent i uses seed ``rng + i``)."""
    from walknet.generator import BatchGenerator

    ck = checkpoint if isinstance(checkpoint, Checkpoint) else Checkpoint.load(checkpoint)
    gen = BatchGenerator(ck, n_agents, rng=rng, config=config)
    J = gen.skeleton.num_joints
    rot = np.empty((n_agents, frames, J, 4))
    trans = np.empty((n_agents, frames, J, 3))
    with _reseeds_counted_not_logged():
        for t in tqdm(range(frames), desc="generating", unit="frame", disable=not progress,
                      leave=False):
            for i, pose in enumerate(gen.step(schedule(t))):
                rot[i, t], trans[i, t] = pose.rotations, pose.translations
    if gen.reseeds:
        log.warning("generation: %d re-seeds (runaway recoveries) among %d agents", gen.reseeds,
                    n_agents)
    return [Motion(gen.skeleton, rot[i], trans[i], gen.fps, f"generated:agent{i}")
            for i in range(n_agents)]


def generate_motions(checkpoint, descriptors: Sequence[Descriptor], seconds: float,
                     seeds: int = 1, rng: int = 0, config=None,
                     progress: bool = False) -> list[list[Motion]]:
    """``seeds`` walks of ``seconds`` per descriptor, all advanced together by one
    BatchGenerator; returns motions[i][s] for descriptor i, seed s (agent i * seeds + s, seed
    ``rng`` + that index)."""
    ck = checkpoint if isinstance(checkpoint, Checkpoint) else Checkpoint.load(checkpoint)
    if not descriptors:
        raise ValueError("generate_motions needs at least one descriptor")
    agents = [d for d in descriptors for _ in range(seeds)]
    frames = max(2, int(round(seconds * ck.spec.fps)))
    motions = generate_schedule(ck, lambda t: agents, len(agents), frames, rng, config, progress)
    return [motions[i * seeds:(i + 1) * seeds] for i in range(len(descriptors))]


@dataclass
class Generated:
    """Gait of the generated walks of one descriptor: per seed (seeds, F), their mean and its
    standard error (F,), and the clips (for the classifier)."""

    descriptor: Descriptor
    per_seed: np.ndarray
    clips: list[Gait]

    @property
    def mean(self) -> np.ndarray:
        """(F,) over the seeds that have the feature (NaN where none has: a walk without steps,
        which every check then counts as a miss)."""
        ok = np.isfinite(self.per_seed)
        total = np.where(ok, self.per_seed, 0.0).sum(0)
        n = ok.sum(0)
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)

    @property
    def se(self) -> np.ndarray:
        """(F,) standard error of ``mean`` over the seeds (0 with fewer than two)."""
        ok = np.isfinite(self.per_seed)
        n = ok.sum(0)
        dev = np.where(ok, self.per_seed - self.mean, 0.0)
        var = (dev ** 2).sum(0) / np.maximum(n - 1, 1)
        return np.where(n >= 2, np.sqrt(var / np.maximum(n, 1)), 0.0)

    def value(self, name: str) -> float:
        return float(self.mean[FEATURES.index(name)])


def measure_generated(checkpoint, descriptors: Sequence[Descriptor], config: EvalConfig,
                      generator_config=None, progress: bool = False) -> list[Generated]:
    motions = generate_motions(checkpoint, descriptors, config.seconds, config.seeds,
                               config.rng, generator_config, progress)
    out = []
    for d, walks in zip(descriptors, motions):
        warm = int(round(config.warmup_s * walks[0].fps))
        kept = [m.slice(warm) for m in walks]
        out.append(Generated(d, np.array([gait_features(m).to_array() for m in kept]),
                             [c for m in kept for c in gait_of_clips(m, config.clip_s)]))
    return out


# --------------------------------------------------------------------------------------------
# The classifier


@dataclass
class NearestCentroid:
    """Standardised nearest-centroid classifier: features scaled by the training set's mean and
    standard deviation, each class its centroid, a sample the class of the nearest centroid.

    classes: (C,). mean, std: (F,). centroids: (C, F) in standardised units.
    """

    classes: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    centroids: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray, y: np.ndarray) -> "NearestCentroid":
        """X (n, F) finite, y (n,) labels; at least two classes."""
        X = np.asarray(X, dtype=float)
        y = np.asarray(y)
        if X.ndim != 2 or len(X) != len(y) or len(X) == 0:
            raise ValueError(f"NearestCentroid.fit: X must be (n, F) with n = len(y) > 0, got "
                             f"{X.shape} and {len(y)} labels")
        if not np.all(np.isfinite(X)):
            raise ValueError("NearestCentroid.fit: the features hold NaN or infinite values")
        classes = np.unique(y)
        if len(classes) < 2:
            raise ValueError(f"NearestCentroid.fit: need at least two classes, got {classes}")
        mean = X.mean(0)
        std = X.std(0)
        std = np.where(std > 1e-12, std, 1.0)  # a constant feature cannot separate anything
        Z = (X - mean) / std
        centroids = np.stack([Z[y == c].mean(0) for c in classes])
        return cls(classes, mean, std, centroids)

    def predict(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.mean.shape[0]:
            raise ValueError(f"NearestCentroid.predict: expected (n, {self.mean.shape[0]}) "
                             f"features, got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("NearestCentroid.predict: the features hold NaN or infinite values")
        Z = (X - self.mean) / self.std
        d = ((Z[:, None, :] - self.centroids[None]) ** 2).sum(-1)
        return self.classes[np.argmin(d, axis=1)]


def balanced_accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> tuple[float, dict]:
    """Mean recall over the classes present in ``y_true``, and each class's recall."""
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    if len(y_true) == 0:
        raise ValueError("balanced_accuracy: no samples")
    recall = {c.item() if hasattr(c, "item") else c: float(np.mean(y_pred[y_true == c] == c))
              for c in np.unique(y_true)}
    return float(np.mean(list(recall.values()))), recall


def held_out_predictions(X: np.ndarray, y: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Leave-one-group-out predictions: each group's samples classified by a NearestCentroid
    trained on all other groups (groups whose removal leaves fewer than two classes are
    classified by a model that still has them all: impossible, so they raise)."""
    pred = np.empty_like(y)
    for g in np.unique(group):
        test = group == g
        pred[test] = NearestCentroid.fit(X[~test], y[~test]).predict(X[test])
    return pred


# --------------------------------------------------------------------------------------------
# Checks


def _descr(valence=2.0, arousal=2.0, direction=0.0, signature="neutral", function="walk"):
    sig = signature if isinstance(signature, dict) else {signature: 1.0}
    return Descriptor(direction=direction, valence=valence, arousal=arousal, signature=sig,
                      function={function: 1.0})


def _fmt(x, width=8, digits=3) -> str:
    return f"{x:{width}.{digits}f}" if np.isfinite(x) else f"{'nan':>{width}}"


def check_direction(gen: dict[float, Generated], data: GaitSet | None,
                    slack: float = 1.0) -> Check:
    """Turning rate against the requested direction (see the module docstring)."""
    ds = sorted(gen)
    turn = {d: gen[d].value("turn_rate") for d in ds}
    signs_ok = all(np.sign(turn[d]) == np.sign(d) for d in ds if d != 0)
    mono = {}
    for side in (1, -1):
        seq = [abs(turn[d]) * (1 if np.sign(turn[d]) == side else -1)
               for d in sorted((d for d in ds if np.sign(d) in (0, side)), key=abs)]
        mono[side] = all(b >= a - slack for a, b in zip(seq, seq[1:]))
    table = ["direction  turn rate (deg/s, + right)  per seed"]
    for d in ds:
        per = " ".join(_fmt(v, 7, 1) for v in gen[d].per_seed[:, FEATURES.index("turn_rate")])
        table.append(f"{d:+9.2f}  {turn[d]:+8.2f}                    {per}")
    slope_gen = float(np.polyfit(ds, [turn[d] for d in ds], 1)[0]) if len(ds) > 1 \
        else float("nan")
    values = {"turn_rate": {str(d): turn[d] for d in ds}, "signs_ok": signs_ok,
              "monotone_right": mono[1], "monotone_left": mono[-1],
              "slope_generated_deg_s_per_unit": slope_gen}
    if data is not None and len(data):
        table.append("data (recorded walks): content, mean direction label, turn rate (deg/s)")
        for c in sorted(set(data.content)):
            sub = data.where(data.content == c)
            table.append(f"  {c:<18} {sub.direction.mean():+6.2f}  "
                         f"{np.nanmean(sub.column('turn_rate')):+8.2f}   ({len(sub)} clips)")
        slope = float(np.polyfit(data.direction, data.column("turn_rate"), 1)[0])
        values["slope_data_deg_s_per_unit"] = slope
        table.append(f"slope of turn rate over direction: data {slope:+.1f}, generated "
                     f"{slope_gen:+.1f} deg/s per unit")
    passed = bool(signs_ok and mono[1] and mono[-1])
    summary = (f"signs {'right' if signs_ok else 'WRONG'} for every D != 0; |turn| grows with |D|: "
               f"right {'yes' if mono[1] else 'NO'}, left {'yes' if mono[-1] else 'NO'}; "
               f"turn at D=+1 {turn[ds[-1]]:+.1f}, D=-1 {turn[ds[0]]:+.1f} deg/s")
    return Check("direction", "turn sign follows D, |turn rate| grows with |D|", passed, summary,
                 table, values)


def _zone_means(data: GaitSet, names) -> dict[tuple, np.ndarray]:
    out = {}
    for z in ZONES:
        m = (data.valence == z[0]) & (data.arousal == z[1])
        if m.any():
            out[z] = np.nanmean(data.matrix(names)[m], axis=0)
    return out


def check_affect(gen: dict[tuple, Generated], data: GaitSet, effect_size: float = 0.3) -> Check:
    """The data's low-versus-high orderings of the affect features, reproduced or not."""
    zones = _zone_means(data, AFFECT_FEATURES)
    X = data.matrix(AFFECT_FEATURES)
    rows, table, hits, counted = [], [], 0, 0
    table.append(f"{'axis':<8}{'feature':<12}{'data low':>9}{'data high':>10}{'d':>6}"
                 f"{'gen low':>9}{'gen high':>9}  ordering")
    for axis, idx in (("arousal", 1), ("valence", 0)):
        low = [z for z in zones if z[idx] == 1.0]
        high = [z for z in zones if z[idx] == 3.0]
        if not low or not high:
            table.append(f"{axis}: the data have no {'low' if not low else 'high'} level")
            continue
        lab = data.arousal if axis == "arousal" else data.valence
        for k, name in enumerate(AFFECT_FEATURES):
            d_low = float(np.mean([zones[z][k] for z in low]))
            d_high = float(np.mean([zones[z][k] for z in high]))
            a, b = X[lab == 1.0, k], X[lab == 3.0, k]
            pooled = math.sqrt(0.5 * (np.var(a) + np.var(b))) if len(a) and len(b) else 0.0
            eff = (d_high - d_low) / pooled if pooled > 0 else 0.0
            g_low = float(np.mean([gen[z].value(name) for z in low]))
            g_high = float(np.mean([gen[z].value(name) for z in high]))
            clear = abs(eff) >= effect_size
            measured = bool(np.isfinite(g_high - g_low))
            same = measured and bool(np.sign(g_high - g_low) == np.sign(d_high - d_low))
            if clear:
                counted += 1
                hits += same
            verdict = ("(no clear data ordering)" if not clear else "same" if same
                       else "REVERSED" if measured else "NO VALUE (walks without steps)")
            table.append(f"{axis:<8}{name:<12}{_fmt(d_low, 9)}{_fmt(d_high, 10)}{eff:+6.2f}"
                         f"{_fmt(g_low, 9)}{_fmt(g_high, 9)}  {verdict}")
            rows.append(dict(axis=axis, feature=name, unit=UNITS[name], data_low=d_low,
                             data_high=d_high, effect_size=eff, gen_low=g_low, gen_high=g_high,
                             counted=clear, reproduced=same, low_zones=low, high_zones=high))
    passed = None if counted == 0 else hits == counted
    summary = f"{hits} of {counted} clear data orderings reproduced"
    return Check("affect orderings", "every clear low/high ordering of the data reproduced",
                 passed, summary, table, {"orderings": rows, "reproduced": hits,
                                          "counted": counted})


def is_between(x: float, a: float, b: float, se: float, slack: float) -> bool:
    """x within [min(a, b), max(a, b)] widened by ``slack`` of |a - b| plus two standard errors."""
    tol = slack * abs(a - b) + 2.0 * se
    return bool(min(a, b) - tol <= x <= max(a, b) + tol)


def _between_rows(label, tested: Generated, na: str, a: Generated, nb: str, b: Generated,
                  slack: float):
    rows, table = [], []
    for name in AFFECT_FEATURES:
        k = FEATURES.index(name)
        x, va, vb = tested.mean[k], a.mean[k], b.mean[k]
        ok = is_between(x, va, vb, tested.se[k], slack)
        rows.append(dict(case=label, feature=name, value=float(x), se=float(tested.se[k]),
                         neighbours={na: float(va), nb: float(vb)}, between=ok))
        table.append(f"  {name:<12}{_fmt(va, 10)} |{_fmt(x, 10)} |{_fmt(vb, 10)}   "
                     f"{'between' if ok else 'OUTSIDE'}")
    return rows, table


def _zone_name(z) -> str:
    return f"(v={z[0]:g}, a={z[1]:g})"


def check_between(gen: dict[tuple, Generated], slack: float = 0.1) -> Check:
    """The calm corner and in-between affects against their neighbours."""
    rows, table = [], []
    for tested, (za, zb) in BETWEEN.items():
        what = "unseen calm corner" if tested == CALM else "in between"
        table.append(f"{what} {_zone_name(tested)}, between {_zone_name(za)} | it | "
                     f"{_zone_name(zb)}")
        r, t = _between_rows(_zone_name(tested), gen[tested], _zone_name(za), gen[za],
                             _zone_name(zb), gen[zb], slack)
        rows += r
        table += t
    hits = sum(r["between"] for r in rows)
    calm = [r for r in rows if r["case"] == _zone_name(CALM)]
    summary = (f"{hits} of {len(rows)} features between their neighbours (calm corner "
               f"{sum(r['between'] for r in calm)} of {len(calm)})")
    return Check("affect interpolation", "calm corner and in-between affects lie between their "
                 "neighbours, every feature", hits == len(rows), summary, table,
                 {"cases": rows, "between": hits, "total": len(rows)})


def check_signature(gen_pure: dict[str, Generated], gen_mix: dict[str, Generated],
                    data: GaitSet | None, slack: float = 0.1) -> Check:
    """Each 50/50 mix of neutral and another signature between the two pure signatures."""
    rows, table = [], []
    base = gen_pure["neutral"]
    for s, mix in gen_mix.items():
        table.append(f"50/50 neutral+{s}, between neutral | it | {s}")
        r, t = _between_rows(f"neutral+{s}", mix, "neutral", base, s, gen_pure[s], slack)
        rows += r
        table += t
        if data is not None:
            d0 = data.where((data.signature == "neutral") & (data.valence == 2)
                            & (data.arousal == 2) & (data.function == "walk"))
            d1 = data.where((data.signature == s) & (data.function == "walk"))
            if len(d0) and len(d1):
                table.append("  data:       " + "  ".join(
                    f"{n} {np.nanmean(d0.column(n)):.2f}->{np.nanmean(d1.column(n)):.2f}"
                    for n in AFFECT_FEATURES))
    hits = sum(r["between"] for r in rows)
    summary = f"{hits} of {len(rows)} features of the mixes between the pure signatures"
    return Check("signature interpolation", "50/50 signature mixes lie between the pure "
                 "signatures, every feature", hits == len(rows), summary, table,
                 {"cases": rows, "between": hits, "total": len(rows)})


def check_recognisability(data: GaitSet, gen: dict[tuple, Generated],
                          margin: float = 0.15) -> Check:
    """Arousal and valence levels of held-out recorded clips and of generated walks."""
    table, values, oks = [], {}, []
    names = CLASSIFIER_FEATURES
    X, groups = data.matrix(names), data.group
    for target in ("arousal", "valence"):
        y = getattr(data, target)
        levels = sorted(set(y.tolist()))
        if len(levels) < 2:
            table.append(f"{target}: the data hold one level only; nothing to recognise")
            values[target] = None
            continue
        held, held_recall = balanced_accuracy(y, held_out_predictions(X, y, groups))
        model = NearestCentroid.fit(X, y)
        gx, gy = [], []
        for z, g in gen.items():
            level = z[1] if target == "arousal" else z[0]
            in_data = np.any((data.valence == z[0]) & (data.arousal == z[1]))
            if level in levels and in_data:
                clips = [c for c in g.clips if np.all(np.isfinite(c.to_array(names)))]
                gx += [c.to_array(names) for c in clips]
                gy += [level] * len(clips)
        if not gx:
            table.append(f"{target}: no generated clip with a cadence to classify")
            values[target] = None
            oks.append(False)
            continue
        gen_rate, gen_recall = balanced_accuracy(np.array(gy), model.predict(np.array(gx)))
        ok = gen_rate >= held - margin
        oks.append(ok)
        values[target] = {"held_out": held, "generated": gen_rate, "chance": 1 / len(levels),
                          "held_out_recall": held_recall, "generated_recall": gen_recall,
                          "recorded_clips": len(y), "recorded_takes": len(np.unique(groups)),
                          "generated_clips": len(gy), "passed": ok}
        table.append(f"{target}: held-out recorded {held:.2f}, generated {gen_rate:.2f} "
                     f"(chance {1 / len(levels):.2f}; {len(y)} recorded clips of "
                     f"{len(np.unique(groups))} takes, {len(gy)} generated clips) "
                     f"{'ok' if ok else 'MISS'}")
        table.append("   recall per level, held-out: " + ", ".join(
            f"{k:g}: {v:.2f}" for k, v in held_recall.items()) + "; generated: " + ", ".join(
            f"{k:g}: {v:.2f}" for k, v in gen_recall.items()))
    rates = [f"{t} {v['generated']:.2f} vs held-out {v['held_out']:.2f}"
             for t, v in values.items() if v]
    passed = all(oks) if oks else None
    return Check("recognisability", f"generated walks recognised no more than {margin:.2f} "
                 "below held-out recorded takes (balanced accuracy, nearest centroid)", passed,
                 "; ".join(rates) or "nothing to classify", table, values)


# --------------------------------------------------------------------------------------------
# Stability


@dataclass(frozen=True)
class StabilityConfig:
    """Long-rollout checks at the corners of the descriptor space.

    minutes: generated per corner. window_s: the span over which liveliness is measured.
    frozen_ratio: a window is frozen when its liveliness (the mean, over body-joint rotation
    columns, of their standard deviation over the window, radians) is below this fraction of the
    data's 5th percentile. range_margin: a frame is out of range when a rotation column or the
    root height leaves the data's [min, max] by more than this fraction of that range.
    max_frozen, max_out: the largest fraction of windows frozen and of frames out of range a
    corner may have; any re-seed (a NaN or runaway the generator recovered from) is a miss.
    """

    minutes: float = 10.0
    window_s: float = 2.0
    frozen_ratio: float = 0.25
    range_margin: float = 0.1
    max_frozen: float = 0.01
    max_out: float = 0.01

    def __post_init__(self):
        if not self.minutes > 0 or not self.window_s > 0:
            raise ValueError(f"StabilityConfig: minutes and window_s must be positive, got "
                             f"{self.minutes}, {self.window_s}")


@dataclass
class DataRanges:
    """The recorded corpus's per-column range and liveliness, what a rollout must stay within,
    with rotations relative to the feature spec's reference (``FeatureSpec.relative``).

    columns: raw column names checked; index: their positions in the raw layout; lo, hi: (C,).
    lively: indices (into the raw layout) of the body-joint rotation columns.
    liveliness_p5, liveliness_median: the 5th percentile and the median of the data's window
    liveliness (radians). reference: the spec's reference rotations they are relative to.
    """

    raw_columns: list[str]
    index: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    lively: np.ndarray
    liveliness_p5: float
    liveliness_median: float
    window_s: float
    reference: np.ndarray | None = None

    @classmethod
    def from_corpus(cls, corpus, window_s: float = 2.0, spec=None) -> "DataRanges":
        """spec: the FeatureSpec whose reference pose the rotations are measured from (default
        the corpus's own; pass the checkpoint's to check a checkpoint)."""
        spec = spec or corpus.spec
        cols = list(spec.columns)
        # Columns constant over the data (joints that never turn) carry no range to leave: the
        # generator writes back their fitted value.
        varies = spec.keep
        rot = [c.endswith(("rot_x", "rot_y", "rot_z")) for c in cols]
        index = np.array([i for i, c in enumerate(cols)
                          if varies[i] and (rot[i] or c == "root.height")], dtype=int)
        lively = np.array([i for i, c in enumerate(cols)
                           if varies[i] and rot[i] and not c.startswith("root.")], dtype=int)
        if len(index) == 0 or len(lively) == 0:
            raise ValueError("the corpus has no joint rotation that varies: no ranges to check")
        # Rotations relative to the mean pose: a take's absolute maps near pi use either branch.
        raws = [spec.relative(t.raw) for t in corpus.takes]
        data = np.concatenate(raws)
        n = max(2, int(round(window_s * corpus.fps)))
        live = [window_liveliness(r[None, a:a + n, lively])[0]
                for r in raws for a in range(0, len(r) - n + 1, n)]
        if not live:
            raise ValueError(f"no take of the corpus is {window_s:g} s long: cannot measure the "
                             "data's liveliness")
        return cls(cols, index, data[:, index].min(0), data[:, index].max(0), lively,
                   float(np.percentile(live, 5)), float(np.median(live)), window_s,
                   spec.reference)


def window_liveliness(raw: np.ndarray) -> np.ndarray:
    """(n,) the mean over columns of each agent's standard deviation over time, for raw columns
    (n, W, C)."""
    return raw.std(axis=1).mean(axis=1)


def descriptor_corners(table: LabelTable) -> list[Descriptor]:
    """Every corner: direction -1/1 x valence 0/4 x arousal 0/4 x each pure signature x each pure
    function."""
    return [Descriptor(direction=d, valence=v, arousal=a, signature={s: 1.0}, function={f: 1.0})
            for d, v, a, s, f in product((-1.0, 1.0), (0.0, 4.0), (0.0, 4.0), table.signatures,
                                         table.functions)]


def _corner_name(d: Descriptor) -> str:
    return (f"D{d.direction:+g} v{d.valence:g} a{d.arousal:g} {next(iter(d.signature))} "
            f"{next(iter(d.function))}")


def check_stability(checkpoint, ranges: DataRanges, config: StabilityConfig = StabilityConfig(),
                    corners: Sequence[Descriptor] | None = None, generator_config=None,
                    rng: int = 0, progress: bool = False) -> Check:
    """``config.minutes`` of generation at every corner at once (one BatchGenerator agent each):
    no re-seed, no frozen window, no frame out of the data's ranges (see StabilityConfig).
    ``generator_config``'s freeze watchdog is turned off (GeneratorConfig.freeze_s)."""
    from walknet.generator import BatchGenerator, GeneratorConfig

    ck = checkpoint if isinstance(checkpoint, Checkpoint) else Checkpoint.load(checkpoint)
    if list(ck.spec.columns) != list(ranges.raw_columns):
        raise CheckpointMismatch("the data ranges come from a corpus with another feature layout "
                                 "than the checkpoint's")
    a, b = ck.spec.reference, ranges.reference
    if (a is None) != (b is None) or (a is not None and not np.allclose(a, b, atol=1e-6)):
        raise CheckpointMismatch("the data ranges measure rotations from another reference pose "
                                 "than the checkpoint's: build them with "
                                 "DataRanges.from_corpus(corpus, spec=checkpoint.spec)")
    corners = list(corners) if corners is not None else descriptor_corners(ck.table)
    n = len(corners)
    # The freeze watchdog stays off here: this check measures whether the model itself freezes,
    # and a watchdog's re-seed would hide a frozen figure behind a pose jump.
    gen = BatchGenerator(ck, n, rng=rng,
                         config=replace(generator_config or GeneratorConfig(), freeze_s=0.0))
    W = max(2, int(round(config.window_s * gen.fps)))
    frames = max(W, int(round(config.minutes * 60 * gen.fps)))
    span = ranges.hi - ranges.lo
    lo, hi = ranges.lo - config.range_margin * span, ranges.hi + config.range_margin * span
    buf = np.empty((n, W, len(ranges.lively)))
    frozen = np.zeros(n, int)
    windows = 0
    out = np.zeros(n, int)
    worst = np.full(n, -np.inf)
    nonfinite = np.zeros(n, int)
    speed = np.zeros(n)
    lively = np.zeros(n)
    floor = config.frozen_ratio * ranges.liveliness_p5
    vel = [ranges.raw_columns.index(c) for c in ("root.vel_x", "root.vel_z")]
    steps = tqdm(range(frames), desc="stability", unit="frame", disable=not progress)
    with _reseeds_counted_not_logged():
        for t in steps:
            poses = gen.step(corners)
            x = gen.window[:, -1]
            finite = np.all(np.isfinite(x), axis=1) & np.array(
                [np.all(np.isfinite(p.translations)) for p in poses])
            nonfinite += ~finite
            raw = ck.spec.decode_relative(np.where(np.isfinite(x), x, 0.0))
            vals = raw[:, ranges.index]
            excess = np.maximum(lo - vals, vals - hi) / np.where(span > 0, span, 1.0)
            worst = np.maximum(worst, excess.max(axis=1) + config.range_margin)
            out += np.any(excess > 0, axis=1)
            speed += np.hypot(raw[:, vel[0]], raw[:, vel[1]])
            buf[:, t % W] = raw[:, ranges.lively]
            if t % W == W - 1:
                windows += 1
                live = window_liveliness(buf)
                lively += live
                frozen += live < floor
    reseeds = np.asarray(gen.reseeds_per_agent)
    rows, table = [], [f"{'corner':<40}{'reseeds':>8}{'frozen':>8}{'out':>8}{'worst':>7}"
                       f"{'speed':>7}{'live':>6}{'held':>6}"]
    for i, d in enumerate(corners):
        fz, of = frozen[i] / max(windows, 1), out[i] / frames
        ok = reseeds[i] == 0 and nonfinite[i] == 0 and fz <= config.max_frozen \
            and of <= config.max_out
        rows.append(dict(corner=d.to_dict(), reseeds=int(reseeds[i]),
                         nonfinite_frames=int(nonfinite[i]), frozen_fraction=float(fz),
                         out_of_range_fraction=float(of), worst_excess=float(worst[i]),
                         mean_speed=float(speed[i] / frames),
                         liveliness=float(lively[i] / max(windows, 1)),
                         gains_held=int(gen.bounded[i]), passed=bool(ok)))
        table.append(f"{_corner_name(d):<40}{reseeds[i]:>8d}{fz:>8.3f}{of:>8.3f}"
                     f"{worst[i]:>+7.2f}{speed[i] / frames:>7.2f}"
                     f"{rows[-1]['liveliness'] / ranges.liveliness_median:>6.2f}"
                     f"{gen.bounded[i]:>6d}")
    table.append("frozen: fraction of windows frozen; out: fraction of frames out of range; "
                 "worst: largest excursion beyond the data's range, in units of that range "
                 "(< 0 inside); speed: mean root speed, m/s; live: mean liveliness over the "
                 "data's median; held: context gains held at their trained range "
                 "(GeneratorConfig.bound_gains)")
    n_ok = sum(r["passed"] for r in rows)
    summary = (f"{n_ok} of {n} corners stable over {frames / gen.fps / 60:.2f} min "
               f"(re-seeds {int(reseeds.sum())}, non-finite frames {int(nonfinite.sum())}, "
               f"max frozen {frozen.max() / max(windows, 1):.3f}, max out of range "
               f"{out.max() / frames:.3f}, min speed {speed.min() / frames:.2f} m/s)")
    aim = (f"no NaN/re-seed; frozen windows ({config.window_s:g} s liveliness < "
           f"{config.frozen_ratio:g} x data's 5th percentile {ranges.liveliness_p5:.3f} rad) <= "
           f"{config.max_frozen:g}; frames beyond the data's range + {config.range_margin:g} <= "
           f"{config.max_out:g}")
    return Check("stability", aim, n_ok == n, summary, table,
                 {"minutes": frames / gen.fps / 60, "corners": rows,
                  "liveliness_p5": ranges.liveliness_p5,
                  "liveliness_median": ranges.liveliness_median, "config": asdict(config)})


# --------------------------------------------------------------------------------------------
# Everything


@dataclass
class EvalReport:
    checks: list[Check]
    meta: dict

    @property
    def passed(self) -> bool:
        return all(c.passed is not False for c in self.checks)

    def to_dict(self) -> dict:
        return {"meta": _jsonable(self.meta), "checks": [c.to_dict() for c in self.checks],
                "passed": sum(c.passed is True for c in self.checks),
                "missed": sum(c.passed is False for c in self.checks)}

    def format(self) -> str:
        lines = [f"WalkNet evaluation of {self.meta.get('checkpoint', '?')}"]
        lines += [f"  {k}: {v}" for k, v in self.meta.items() if k != "checkpoint"]
        lines += [c.format() for c in self.checks]
        lines.append(f"{sum(c.passed is True for c in self.checks)} passed, "
                     f"{sum(c.passed is False for c in self.checks)} missed, "
                     f"{sum(c.passed is None for c in self.checks)} not decidable")
        return "\n".join(lines)


def evaluation_descriptors(table: LabelTable, directions: Sequence[float]):
    """The descriptors the gait checks need, by role: {"direction": {D: d}, "zone": {(v, a): d},
    "signature": {name: d}, "mix": {name: d}}."""
    roles = {"direction": {D: _descr(direction=D) for D in directions},
             "zone": {z: _descr(*z) for z in list(ZONES) + [z for z in BETWEEN if z not in ZONES]},
             "signature": {s: _descr(signature=s) for s in table.signatures},
             "mix": {s: _descr(signature={table.signatures[0]: 0.5, s: 0.5})
                     for s in table.signatures[1:]}}
    return roles


def evaluate(checkpoint, corpus, config: EvalConfig = EvalConfig(),
             stability: StabilityConfig | None = StabilityConfig(), generator_config=None,
             progress: bool = False) -> EvalReport:
    """Every check of the module docstring on ``checkpoint`` (a Checkpoint or a path) against
    ``corpus`` (a Corpus with the checkpoint's feature layout); ``stability=None`` skips the long
    rollouts."""
    source = "<in memory>" if isinstance(checkpoint, Checkpoint) else str(checkpoint)
    ck = checkpoint if isinstance(checkpoint, Checkpoint) else Checkpoint.load(checkpoint)
    if list(corpus.spec.columns) != list(ck.spec.columns):
        raise CheckpointMismatch(f"the corpus (skeleton {corpus.skeleton.fingerprint()}) has "
                                 "another feature layout than the checkpoint (skeleton "
                                 f"{ck.skeleton.fingerprint()}): evaluate on the data it was "
                                 "trained on")
    roles = evaluation_descriptors(ck.table, config.directions)
    flat = [(role, key, d) for role, ds in roles.items() for key, d in ds.items()]
    unique: list[Descriptor] = []
    for _, _, d in flat:
        if d not in unique:
            unique.append(d)
    log.info("evaluation: %d descriptors x %d seeds x %g s", len(unique), config.seeds,
             config.seconds)
    measured = measure_generated(ck, unique, config, generator_config, progress)
    by_role = {role: {} for role in roles}
    for role, key, d in flat:
        by_role[role][key] = measured[unique.index(d)]

    recorded = recorded_gait(corpus, config.clip_s)
    walks = recorded.where(recorded.function == "walk")
    affect = affect_walks(recorded, config.contents)
    checks = [check_direction(by_role["direction"], walks, config.monotone_slack)]
    if len(affect):
        checks.append(check_affect(by_role["zone"], affect, config.effect_size))
    else:
        checks.append(Check("affect orderings", "data orderings reproduced", None,
                            f"no neutral-signature walks of contents {config.contents} in the "
                            "corpus"))
    checks.append(check_between(by_role["zone"], config.between_slack))
    checks.append(check_signature(by_role["signature"], by_role["mix"], walks,
                                  config.between_slack))
    if len(affect) and len(np.unique(affect.group)) > 1:
        checks.append(check_recognisability(affect, by_role["zone"], config.recognition_margin))
    else:
        checks.append(Check("recognisability", "held-out versus generated rates", None,
                            "fewer than two recorded takes to train and test on"))
    if stability is not None:
        checks.append(check_stability(ck, DataRanges.from_corpus(corpus, stability.window_s,
                                                                 spec=ck.spec),
                                      stability, generator_config=generator_config,
                                      rng=config.rng, progress=progress))
    gcfg = generator_config.to_dict() if generator_config is not None else "GeneratorConfig()"
    meta = {"checkpoint": source, "corpus": corpus.source,
            "recorded_takes": len(corpus.takes), "recorded_clips": len(recorded),
            "affect_clips": len(affect), "generated_descriptors": len(unique),
            "config": asdict(config), "generator": gcfg}
    return EvalReport(checks, meta)
