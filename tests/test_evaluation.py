"""The evaluation: its classifier and verdicts on known inputs, every check on a tiny model, the
stability check catching frozen and runaway models, the figures and the CLI."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from apps.cli import main
from walknet.bvh import write_bvh
from walknet.checkpoint import Checkpoint, CheckpointMismatch
from walknet.corpus import Corpus
from walknet.descriptor import Descriptor
from walknet.evaluation import (CLASSIFIER_FEATURES, FEATURES, ZONES, DataRanges, EvalConfig,
                                GaitSet, Generated, NearestCentroid, StabilityConfig,
                                balanced_accuracy, check_affect, check_direction,
                                check_stability, evaluate, held_out_predictions, is_between,
                                recorded_gait)
from walknet.figures import draw_figures
from walknet.gait import gait_features
from walknet.synthetic import make_walk
from walknet.train import TrainingData

from _model_helpers import train_tiny

torch.set_num_threads(1)

# Bandai-style names, so the shipped table labels them: speed rises with arousal, as in the data.
TAKES = {
    "dataset-2_walk_exhausted": dict(speed=0.7),
    "dataset-2_walk_normal": dict(speed=1.2),
    "dataset-2_walk_active": dict(speed=1.7),
    "dataset-1_walk_sad": dict(speed=0.6),
    "dataset-1_walk_happy": dict(speed=1.6),
    "dataset-2_walk-turn-right_normal": dict(speed=1.1, turn_rate=0.6),
    "dataset-2_walk-turn-left_normal": dict(speed=1.1, turn_rate=-0.6),
}
SHORT = EvalConfig(seconds=5.0, warmup_s=1.0, seeds=2, clip_s=2.0)


@pytest.fixture(scope="module")
def takes_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("takes")
    for k, (name, kw) in enumerate(TAKES.items()):
        for rep in (1, 2):
            write_bvh(folder / f"{name}_{rep:03d}.bvh", make_walk(seconds=4.0, seed=10 * k + rep,
                                                                  **kw))
    return folder


@pytest.fixture(scope="module")
def corpus(takes_dir):
    return Corpus.from_folder(takes_dir, progress=False)


@pytest.fixture(scope="module")
def tiny(corpus, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "tiny.safetensors"
    ck = train_tiny(path, epochs=3, data=TrainingData.from_corpus(corpus))
    return path, ck


# --- the classifier ------------------------------------------------------------------------------


def walk_features(speeds, seeds):
    X, y, group = [], [], []
    for s in speeds:
        for seed in seeds:
            g = gait_features(make_walk(seconds=3.0, speed=s, seed=seed))
            X.append(g.to_array(CLASSIFIER_FEATURES))
            y.append(s)
            group.append(seed)
    return np.array(X), np.array(y), np.array(group)


def test_nearest_centroid_recognises_clearly_different_walks_it_was_not_trained_on():
    X, y, group = walk_features((0.6, 1.2, 1.8), range(4))
    pred = held_out_predictions(X, y, group)
    rate, recall = balanced_accuracy(y, pred)
    assert rate == 1.0 and set(recall) == {0.6, 1.2, 1.8}


def test_nearest_centroid_is_at_chance_on_labels_that_carry_no_information():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 4))
    y = rng.integers(0, 3, size=300)
    pred = held_out_predictions(X, y, np.arange(300) % 30)
    assert balanced_accuracy(y, pred)[0] < 0.45


def test_nearest_centroid_standardises_features():
    # Class information in a small-valued feature is not drowned by a large, uninformative one.
    rng = np.random.default_rng(1)
    y = np.repeat([0, 1], 50)
    X = np.stack([rng.normal(0, 1000, 100), y * 0.01 + rng.normal(0, 0.001, 100)], -1)
    model = NearestCentroid.fit(X, y)
    assert np.mean(model.predict(X) == y) > 0.95


def test_balanced_accuracy_weighs_every_class_alike():
    y = np.array([1, 1, 1, 1, 2, 2])
    pred = np.array([1, 1, 1, 1, 1, 2])
    rate, recall = balanced_accuracy(y, pred)
    assert recall == {1: 1.0, 2: 0.5} and rate == 0.75


def test_classifier_refuses_bad_input():
    with pytest.raises(ValueError, match="two classes"):
        NearestCentroid.fit(np.ones((4, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        NearestCentroid.fit(np.array([[np.nan, 1.0], [0.0, 1.0]]), np.array([0, 1]))
    model = NearestCentroid.fit(np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([0, 1]))
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        model.predict(np.zeros((3, 3)))


# --- verdicts on known inputs --------------------------------------------------------------------


def test_between_allows_its_slack_and_the_noise():
    assert is_between(1.5, 1.0, 2.0, se=0.0, slack=0.1)
    assert is_between(2.05, 2.0, 1.0, se=0.0, slack=0.1)
    assert not is_between(2.2, 1.0, 2.0, se=0.0, slack=0.1)
    assert is_between(2.2, 1.0, 2.0, se=0.06, slack=0.1)
    assert not is_between(float("nan"), 1.0, 2.0, se=0.0, slack=0.1)


def generated(**values):
    """A Generated whose two seeds both have the given features (others 1.0)."""
    row = np.array([values.get(n, 1.0) for n in FEATURES])
    return Generated(Descriptor(), np.stack([row, row]), [])


def test_direction_passes_when_turning_follows_the_request():
    good = {d: generated(turn_rate=30 * d + 2 * np.sign(d)) for d in (-1, -0.5, 0, 0.5, 1)}
    c = check_direction(good, None)
    assert c.passed and c.values["signs_ok"]
    assert c.values["slope_generated_deg_s_per_unit"] == pytest.approx(32.0, rel=0.05)


@pytest.mark.parametrize("broken, why", [
    ({0.5: -3.0}, "signs_ok"),            # a right request turning left
    ({1.0: 5.0, 0.5: 15.0}, "monotone_right"),   # turning less for a stronger request
])
def test_direction_misses_wrong_sign_or_shrinking_turns(broken, why):
    turns = {-1: -30.0, -0.5: -15.0, 0: 0.0, 0.5: 15.0, 1: 30.0}
    turns.update(broken)
    c = check_direction({d: generated(turn_rate=t) for d, t in turns.items()}, None)
    assert c.passed is False and c.values[why] is False


def gait_set(rows):
    """A GaitSet of (valence, arousal, speed) rows, one take each."""
    X = np.ones((len(rows), len(FEATURES)))
    X[:, FEATURES.index("speed")] = [r[2] for r in rows]
    n = len(rows)
    return GaitSet(X, np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], float),
                   np.zeros(n), np.arange(n), np.array(["neutral"] * n, object),
                   np.array(["walk"] * n, object), np.array(["walk"] * n, object))


def test_affect_orderings_follow_the_data():
    rng = np.random.default_rng(2)
    data = gait_set([(2.0, a, 0.5 * a + rng.normal(0, 0.05))
                     for a in (1, 2, 3) for _ in range(5)])
    same = {z: generated(speed=0.4 * z[1]) for z in ZONES}
    reversed_ = {z: generated(speed=2.0 - 0.4 * z[1]) for z in ZONES}
    ok = check_affect(same, data)
    assert ok.values["counted"] == 1 and ok.passed  # speed over arousal; the rest is flat
    bad = check_affect(reversed_, data)
    assert bad.passed is False and bad.values["reproduced"] == 0
    flat = gait_set([(2.0, a, 1.0) for a in (1, 2, 3) for _ in range(3)])
    assert check_affect(same, flat).passed is None  # the data order nothing


# --- everything on a tiny model ------------------------------------------------------------------


def test_evaluate_runs_every_check_on_a_tiny_model(tiny, corpus):
    _, ck = tiny
    report = evaluate(ck, corpus, SHORT, StabilityConfig(minutes=0.05, window_s=1.0))
    names = [c.name for c in report.checks]
    assert names == ["direction", "affect orderings", "affect interpolation",
                     "signature interpolation", "recognisability", "stability"]
    for c in report.checks:
        assert c.verdict in ("PASS", "MISS", "N/A") and c.summary
    rec = report.checks[4].values["arousal"]
    assert 0.0 <= rec["held_out"] <= 1.0 and 0.0 <= rec["generated"] <= 1.0
    assert rec["recorded_takes"] == 10  # straight neutral walks: 5 styles x 2
    stab = report.checks[5].values
    assert len(stab["corners"]) == 2 * 2 * 2 * 5 * 2
    text = report.format()
    assert "recognisability" in text and "held-out" in text
    json.dumps(report.to_dict())  # JSON-able, NaN written as null


def test_recorded_gait_labels_every_clip(corpus):
    gs = recorded_gait(corpus, 2.0)
    assert len(gs) == 2 * len(corpus.takes)  # 4 s takes in two clips
    fast = gs.where((gs.arousal == 3) & (gs.content == "walk"))
    slow = gs.where((gs.arousal == 1) & (gs.content == "walk"))
    assert fast.column("speed").mean() > slow.column("speed").mean() + 0.5
    right = gs.where(gs.content == "walk-turn-right")
    assert (right.direction > 0).all() and (right.column("turn_rate") > 20).all()


def altered(ck: Checkpoint, **params) -> Checkpoint:
    new = {k: v.clone() for k, v in ck.params.items()}
    for k, f in params.items():
        new[k] = f(new[k])
    return Checkpoint(ck.fcrbm, new, ck.skeleton, ck.spec, ck.table, ck.neutral_window,
                      dict(ck.record))


def test_stability_catches_a_frozen_pose(tiny, corpus):
    _, ck = tiny
    # No weights at all: every frame is the data's mean pose, standing still.
    frozen = altered(ck, **{n: torch.zeros_like for n in ck.params})
    ranges = DataRanges.from_corpus(corpus, window_s=1.0)
    corner = [Descriptor()]
    c = check_stability(frozen, ranges, StabilityConfig(minutes=0.1, window_s=1.0), corner)
    assert c.passed is False
    row = c.values["corners"][0]
    assert row["frozen_fraction"] == 1.0 and row["reseeds"] == 0


def test_stability_catches_runaways_and_out_of_range_drift(tiny, corpus):
    _, ck = tiny
    ranges = DataRanges.from_corpus(corpus, window_s=1.0)
    config = StabilityConfig(minutes=0.1, window_s=1.0)
    runaway = altered(ck, a=lambda a: a + 50.0)
    row = check_stability(runaway, ranges, config, [Descriptor()]).values["corners"][0]
    assert row["reseeds"] > 0 and not row["passed"]
    # 5 standard deviations: below the generator's runaway bound, far outside the data.
    drift = altered(ck, **{n: torch.zeros_like for n in ck.params if n != "a"},
                    a=lambda a: torch.full_like(a, 5.0))
    row = check_stability(drift, ranges, config, [Descriptor()]).values["corners"][0]
    assert row["reseeds"] == 0 and row["out_of_range_fraction"] == 1.0 and not row["passed"]


def test_data_ranges_hold_the_recorded_takes_relative_to_the_mean_pose(corpus):
    ranges = DataRanges.from_corpus(corpus, window_s=1.0)
    raw = np.concatenate([corpus.spec.relative(t.raw) for t in corpus.takes])[:, ranges.index]
    assert np.all(raw >= ranges.lo) and np.all(raw <= ranges.hi)
    assert ranges.liveliness_p5 > 0.01  # recorded walks move their joints
    assert "root.height" in [ranges.raw_columns[i] for i in ranges.index]


def test_ranges_measured_from_another_reference_pose_are_refused(tiny, corpus):
    _, ck = tiny
    ranges = DataRanges.from_corpus(corpus, window_s=1.0)
    turned = np.roll(ranges.reference, 1, axis=1)  # other unit quaternions
    moved = DataRanges(**{**ranges.__dict__, "reference": turned})
    with pytest.raises(CheckpointMismatch, match="reference pose"):
        check_stability(ck, moved, StabilityConfig(minutes=0.01, window_s=1.0), [Descriptor()])


def test_config_refuses_walks_too_short_for_a_clip():
    with pytest.raises(ValueError, match="clip"):
        EvalConfig(seconds=3.0, warmup_s=2.0, clip_s=2.0)
    with pytest.raises(ValueError, match="directions"):
        replace(SHORT, directions=(0.0, 1.5))


# --- figures and the command line ----------------------------------------------------------------


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_figures_are_written_as_png(tiny, corpus, tmp_path):
    from PIL import Image

    _, ck = tiny
    paths = draw_figures(ck, tmp_path / "figs", recorded_gait(corpus, 2.0), seconds=4.0)
    assert [p.name for p in paths] == ["figure4_affect_transition.png", "figure5a_paths.png"]
    for p in paths:
        assert p.read_bytes()[:8] == PNG_MAGIC
        with Image.open(p) as im:
            im.verify()
            assert im.size[0] > 300 and im.size[1] > 300


def test_cli_eval_prints_verdicts_and_writes_json(tiny, takes_dir, tmp_path, capsys):
    path, _ = tiny
    out = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(path), "--data", str(takes_dir), "--seconds", "7",
                 "--seeds", "1", "--minutes", "0", "--no-progress", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "direction" in text and ("[PASS]" in text or "[MISS]" in text)
    doc = json.loads(out.read_text())
    assert [c["name"] for c in doc["checks"]][-1] == "recognisability"  # stability skipped
    assert doc["passed"] + doc["missed"] <= len(doc["checks"])


@pytest.mark.parametrize("argv, message", [
    (["eval", "--checkpoint", "/no/such.safetensors"], "no checkpoint"),
    (["eval", "--data", "/no/such/folder"], "no recorded data"),
    (["eval", "--minutes", "-1"], "--minutes"),
])
def test_cli_eval_failures_are_one_line_errors(argv, message, tiny, capsys):
    path, _ = tiny
    if "--checkpoint" not in argv:
        argv = argv + ["--checkpoint", str(path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_cli_figures_writes_both_pngs(tiny, takes_dir, tmp_path, capsys):
    path, _ = tiny
    assert main(["figures", "--checkpoint", str(path), "--data", str(takes_dir), "--out",
                 str(tmp_path / "f"), "--seconds", "4", "--no-progress"]) == 0
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == [
        "figure4_affect_transition.png", "figure5a_paths.png"]
