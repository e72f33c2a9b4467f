"""The generator: poses frame by frame under a descriptor, validated, recoverable, batchable."""
from __future__ import annotations

import copy
import logging
from dataclasses import replace

import numpy as np
import pytest
import torch

from walknet import BatchGenerator, Checkpoint, Descriptor, Generator, GeneratorConfig
from walknet.checkpoint import CheckpointMismatch, default_checkpoint_path
from walknet.generator import uniforms
from walknet.synthetic import make_walk

from _model_helpers import train_tiny

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Checkpoint:
    return train_tiny(tmp_path_factory.mktemp("gen") / "tiny.safetensors", epochs=3)


def walk(gen, desc, frames):
    return [gen.step(desc) for _ in range(frames)]


def test_step_returns_a_pose_on_the_checkpoint_skeleton(ckpt):
    gen = Generator(ckpt)
    pose = gen.step(Descriptor())
    J = ckpt.skeleton.num_joints
    assert pose.skeleton is ckpt.skeleton and gen.skeleton is ckpt.skeleton
    assert pose.rotations.shape == (J, 4) and pose.translations.shape == (J, 3)
    np.testing.assert_allclose(np.linalg.norm(pose.rotations, axis=1), 1.0, atol=1e-6)
    assert gen.fps == 30.0 and gen.window.shape == (ckpt.fcrbm.n_past, ckpt.fcrbm.n_visible)
    motion = gen.generate(Descriptor(), 10)
    assert motion.num_frames == 10 and np.all(np.isfinite(motion.world_positions()))


def test_the_same_seed_replays_and_other_seeds_differ(ckpt):
    a = walk(Generator(ckpt, rng=3), Descriptor(), 15)
    b = walk(Generator(ckpt, rng=3), Descriptor(), 15)
    c = walk(Generator(ckpt, rng=4), Descriptor(), 15)
    assert all(np.array_equal(p.rotations, q.rotations) for p, q in zip(a, b))
    assert not all(np.allclose(p.rotations, q.rotations) for p, q in zip(a, c))
    gen = Generator(ckpt, rng=3)
    walk(gen, Descriptor(direction=0.5), 7)
    gen.reset()
    again = walk(gen, Descriptor(), 15)
    assert all(np.array_equal(p.translations, q.translations) for p, q in zip(a, again))


@pytest.mark.parametrize("bad, field", [
    (dict(valence=4.5), "valence"), (dict(arousal=-1), "arousal"),
    (dict(direction=1.2), "direction"),
    (dict(valence=float("nan")), "valence"), (dict(signature={"pirate": 1.0}), "pirate"),
    (dict(function={"walk": -1.0}), "negative"),
])
def test_out_of_range_descriptors_are_refused_with_the_field_named(ckpt, bad, field):
    gen = Generator(ckpt)
    with pytest.raises(ValueError, match=field):
        gen.step(Descriptor(**bad))


def test_clamp_uses_the_nearest_valid_descriptor(ckpt):
    gen = Generator(ckpt, rng=1)
    clamped = gen.step(Descriptor(valence=9.0, direction=-3.0), clamp=True)
    edge = Generator(ckpt, rng=1).step(Descriptor(valence=4.0, direction=-1.0))
    np.testing.assert_array_equal(clamped.rotations, edge.rotations)


def test_the_descriptor_may_change_at_any_frame_even_in_place(ckpt):
    d = Descriptor()
    base = walk(Generator(ckpt, rng=2), d, 10)
    gen = Generator(ckpt, rng=2)
    changed = walk(gen, d, 5)
    d.function = {"run": 1.0}  # edited in place after use: must be noticed
    changed += walk(gen, d, 5)
    for p, q in zip(base[:5], changed[:5]):
        np.testing.assert_array_equal(p.rotations, q.rotations)
    assert not np.allclose(base[-1].rotations, changed[-1].rotations)


def test_a_nan_in_the_stream_reseeds_the_agent_and_walking_goes_on(ckpt, caplog, monkeypatch):
    gen = Generator(ckpt, rng=0)
    walk(gen, Descriptor(), 5)
    before = gen.state
    batch = gen._batch
    real = batch._predict
    calls = {"n": 0}

    def poisoned(window, frame):
        calls["n"] += 1
        x = real(window, frame)
        if calls["n"] == 1:
            x = x.clone()
            x[0, 3] = float("nan")
        return x

    monkeypatch.setattr(batch, "_predict", poisoned)
    with caplog.at_level(logging.WARNING, logger="walknet.generator"):
        pose = gen.step(Descriptor())
    assert gen.reseeds == 1
    assert "non-finite" in caplog.text and "re-seeding" in caplog.text
    assert np.all(np.isfinite(pose.translations)) and np.all(np.isfinite(pose.rotations))
    np.testing.assert_allclose(gen.window, ckpt.neutral_window, atol=0)  # back at the neutral seed
    after = gen.state  # the figure stays where it was on the floor
    assert np.hypot(after.x - before.x, after.z - before.z) < 0.2
    rest = walk(gen, Descriptor(), 10)
    assert gen.reseeds == 1 and all(np.all(np.isfinite(p.translations)) for p in rest)


def test_a_runaway_value_reseeds_only_that_agent(ckpt, monkeypatch):
    batch = BatchGenerator(ckpt, 3, rng=0)
    real = batch._predict

    def runaway(window, frame):
        x = real(window, frame).clone()
        x[1, 0] = 150.0  # beyond any recorded feature (45 std at most)
        return x

    monkeypatch.setattr(batch, "_predict", runaway)
    batch.step([Descriptor()] * 3)
    assert batch.reseeds == 1 and batch.reseeds_per_agent.tolist() == [0, 1, 0]


def test_batch_agents_walk_like_single_generators_with_the_same_seeds(ckpt):
    descs = [Descriptor(), Descriptor(direction=0.6, valence=3.0), Descriptor(function="run")]
    batch = BatchGenerator(ckpt, 3, rng=10)
    singles = [Generator(ckpt, rng=10 + i) for i in range(3)]
    for t in range(30):
        together = batch.step(descs)
        for i, g in enumerate(singles):
            alone = g.step(descs[i])
            np.testing.assert_allclose(together[i].rotations, alone.rotations, atol=1e-4)
            np.testing.assert_allclose(together[i].translations, alone.translations, atol=1e-4)
    with pytest.raises(ValueError, match="expected 3 descriptors"):
        batch.step(descs[:2])


def test_counter_based_random_numbers_are_uniform_and_per_agent_and_frame():
    u = uniforms(np.array([0, 1]), np.array([5, 6]), 20000)  # (agent, frame, position)
    assert u.shape == (2, 2, 20000) and u.dtype == np.float32 and 0 <= u.min() and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.01 and abs(u.var() - 1 / 12) < 0.005
    for a, b in [(u[0, 0], u[1, 0]), (u[0, 0], u[0, 1])]:  # across agents, across frames
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.03
    alone = uniforms(np.array([1]), np.array([6]), 20000)
    np.testing.assert_array_equal(alone[0, 0], u[1, 1])


def test_seed_windows_are_checked_against_the_checkpoint(ckpt):
    N, D = ckpt.fcrbm.n_past, ckpt.fcrbm.n_visible
    Generator(ckpt, seed_window=np.zeros((N, D))).step(Descriptor())
    with pytest.raises(CheckpointMismatch, match=ckpt.feature_fingerprint):
        Generator(ckpt, seed_window=np.zeros((N, D + 1)))
    with pytest.raises(ValueError, match="NaN"):
        Generator(ckpt, seed_window=np.full((N, D), np.nan))
    other = make_walk(seconds=1.0)
    other.skeleton = copy.deepcopy(other.skeleton)
    other.skeleton.offsets[other.skeleton.index("LowerLeg_L")] *= 1.3
    with pytest.raises(CheckpointMismatch) as err:
        Generator(ckpt, seed_window=other)
    assert ckpt.skeleton_fingerprint in str(err.value)
    assert other.skeleton.fingerprint() in str(err.value)


def test_a_seed_motion_is_continued_from_where_it_ends(ckpt):
    take = make_walk(seconds=2.0, speed=1.2, seed=5)
    gen = Generator(ckpt, seed_window=take)
    end = take.world_positions()[-1, take.skeleton.root_index()]
    assert np.hypot(gen.state.x - end[0], gen.state.z - end[2]) < 1e-6
    first = gen.step(Descriptor())
    root = first.translations[take.skeleton.root_index()]
    assert 0 < np.hypot(root[0] - end[0], root[2] - end[2]) < 0.2  # one frame's step onwards


def test_config_is_validated():
    with pytest.raises(ValueError, match="n_gibbs"):
        GeneratorConfig(n_gibbs=-1)
    with pytest.raises(ValueError, match="runaway_rms"):
        GeneratorConfig(runaway_rms=0)
    with pytest.raises(ValueError, match="runaway_abs"):
        GeneratorConfig(runaway_abs=float("nan"))


def test_the_shipped_checkpoint_loads_and_walks():
    path = default_checkpoint_path()
    if not path.exists():
        pytest.skip(f"the shipped checkpoint {path} is absent")
    ck = Checkpoint.load(path)
    assert ck.train_state is None and ck.record["complete"] and ck.record["takes"] > 500
    assert ck.gain_bounds is not None  # see walknet/data/LICENSE-checkpoint.md
    assert path.stat().st_size < 8e6
    gen = Generator(ck, rng=0)
    poses = walk(gen, Descriptor(), 90)
    root = np.array([p.translations[ck.skeleton.root_index()] for p in poses])
    speed = np.linalg.norm(np.diff(root[30:, [0, 2]], axis=0), axis=1).mean() * gen.fps
    assert 0.5 < speed < 2.5 and gen.reseeds == 0


def test_the_shipped_checkpoint_turns_the_way_it_is_asked():
    path = default_checkpoint_path()
    if not path.exists():
        pytest.skip(f"the shipped checkpoint {path} is absent")
    ck = Checkpoint.load(path)
    turn = {}
    for d in (-0.6, 0.6):
        gen = Generator(ck, rng=0)
        walk(gen, Descriptor(direction=d), 30)
        start = gen.state.yaw
        walk(gen, Descriptor(direction=d), 90)
        turn[d] = np.degrees(gen.state.yaw - start)  # yaw grows turning left (about +Y)
    assert turn[0.6] < -45 and turn[-0.6] > 45


# --- gain bounds: descriptors beyond the training labels ------------------------------------------

BEYOND = Descriptor(valence=4.0, arousal=0.0, direction=1.0)


def held_gains(gen):
    """The context gains the generator runs on (its factored form's)."""
    return gen._context.g


def test_training_records_the_range_every_context_gain_took(ckpt):
    from _model_helpers import synthetic_data
    bounds = ckpt.gain_bounds
    assert bounds is not None
    g = ckpt.model().gains(torch.from_numpy(synthetic_data().contexts()))
    for t, lo, hi in zip(g, bounds.lo, bounds.hi):
        assert torch.all(t >= lo) and torch.all(t <= hi)
        assert torch.allclose(t.min(0).values, lo) and torch.allclose(t.max(0).values, hi)
    beyond = ckpt.model().gains(torch.from_numpy(BEYOND.to_vector(ckpt.table)[None]).float())
    assert bounds.apply(beyond)[1].item() > 0


def test_a_descriptor_inside_the_training_contexts_walks_as_without_bounds(ckpt):
    bounded = Generator(ckpt, rng=3, config=GeneratorConfig(bound_gains=True))
    free = Generator(ckpt, rng=3, config=GeneratorConfig(bound_gains=False))
    for _ in range(20):
        a, b = bounded.step(Descriptor()), free.step(Descriptor())
        np.testing.assert_array_equal(a.rotations, b.rotations)
    assert bounded._batch.bounded.tolist() == [0]


def test_gains_are_bounded_by_default():
    assert GeneratorConfig().bound_gains is True


def test_a_descriptor_beyond_the_training_labels_is_held_at_the_trained_range(ckpt):
    bounded = BatchGenerator(ckpt, 1, rng=3, config=GeneratorConfig(bound_gains=True))
    free = BatchGenerator(ckpt, 1, rng=3, config=GeneratorConfig(bound_gains=False))
    for _ in range(20):
        a, b = bounded.step([BEYOND]), free.step([BEYOND])
    assert bounded.bounded[0] > 0 and free.bounded[0] == 0
    assert not np.allclose(a[0].rotations, b[0].rotations)
    lo, hi = ckpt.gain_bounds
    for t, l, h in zip(held_gains(bounded), lo, hi):
        assert torch.all(t >= l) and torch.all(t <= h)
    # one agent (collapsed products, factored once held) and a batch still agree
    batch = BatchGenerator(ckpt, 2, rng=[3, 4], config=GeneratorConfig(bound_gains=True))
    single = BatchGenerator(ckpt, 1, rng=3, config=GeneratorConfig(bound_gains=True))
    for _ in range(20):
        together, alone = batch.step([BEYOND, Descriptor()]), single.step([BEYOND])
        np.testing.assert_allclose(together[0].rotations, alone[0].rotations, atol=1e-4)
    assert batch.bounded.tolist()[1] == 0 and batch.bounded[0] == single.bounded[0] > 0


def test_beyond_the_labels_affect_the_coupling_stays_at_the_labels_and_the_past_extrapolates(ckpt):
    from walknet.fcrbm import HELD_GAINS

    at_labels = Descriptor(valence=3.0, arousal=1.0, direction=1.0)   # BEYOND held to 1-3
    held = BatchGenerator(ckpt, 1, rng=3)                              # hold_coupling: default
    free = BatchGenerator(ckpt, 1, rng=3, config=GeneratorConfig(hold_coupling=False))
    labels = BatchGenerator(ckpt, 1, rng=3)
    for _ in range(20):
        a, b, c = held.step([BEYOND]), free.step([BEYOND]), labels.step([at_labels])
    g_held, g_free = held_gains(held), held_gains(free)
    labels_gains, _ = ckpt.gain_bounds.apply(ckpt.model().gains(
        torch.from_numpy(at_labels.to_vector(ckpt.table)[None]).float()))
    for name in g_held._fields:
        if name in HELD_GAINS:
            assert torch.equal(getattr(g_held, name), getattr(labels_gains, name)), name
        else:   # the past's gains follow the descriptor, as without holding
            assert torch.equal(getattr(g_held, name), getattr(g_free, name)), name
    assert not torch.equal(g_held.gA, labels_gains.gA)
    # So the corner walks unlike both the unheld model and the labels' own corner.
    assert not np.allclose(a[0].rotations, b[0].rotations)
    assert not np.allclose(a[0].rotations, c[0].rotations)


def test_holding_the_coupling_changes_nothing_inside_the_labels_affect_range(ckpt):
    inside = Descriptor(valence=1.5, arousal=3.0, direction=-0.5, signature={"neutral": 0.5,
                                                                              "elderly": 0.5})
    held = Generator(ckpt, rng=5)
    free = Generator(ckpt, rng=5, config=GeneratorConfig(hold_coupling=False))
    for _ in range(20):
        np.testing.assert_array_equal(held.step(inside).rotations, free.step(inside).rotations)


def test_gain_bounds_survive_a_save_and_files_without_them_run_unbounded(ckpt, tmp_path):
    back = Checkpoint.load(ckpt.save(tmp_path / "b.safetensors"))
    for a, b in zip(back.gain_bounds.lo + back.gain_bounds.hi, ckpt.gain_bounds.lo + ckpt.gain_bounds.hi):
        assert torch.equal(a, b)
    assert back.stripped().gain_bounds is not None
    old = Checkpoint.load(replace(ckpt, gain_bounds=None).save(tmp_path / "old.safetensors"))
    assert old.gain_bounds is None
    gen = BatchGenerator(old, 1, rng=0, config=GeneratorConfig(bound_gains=True))
    gen.step([BEYOND])
    assert gen.bounded[0] == 0


def test_inconsistent_gain_bounds_are_refused(ckpt):
    from walknet.checkpoint import CheckpointError
    from walknet.fcrbm import GainBounds
    lo, hi = ckpt.gain_bounds
    with pytest.raises((CheckpointError, ValueError), match="lo <= hi"):
        replace(ckpt, gain_bounds=GainBounds(hi._replace(gW=hi.gW + 1), hi))
    with pytest.raises((CheckpointError, ValueError), match="shapes"):
        replace(ckpt, gain_bounds=GainBounds(lo._replace(a_z=lo.a_z[:-1]), hi))


def test_older_checkpoints_get_bounds_from_their_training_data_only(ckpt):
    from walknet.train import with_gain_bounds
    from _model_helpers import synthetic_data
    again = with_gain_bounds(replace(ckpt, gain_bounds=None), synthetic_data())
    for a, b in zip(again.gain_bounds.lo, ckpt.gain_bounds.lo):
        assert torch.allclose(a, b)
    other = synthetic_data(seconds=2.0)
    other_spec = replace(other, spec=replace(other.spec, std=other.spec.std * 2))
    with pytest.raises(CheckpointMismatch):
        with_gain_bounds(ckpt, other_spec)


def test_the_shipped_checkpoint_walks_every_zone_of_the_labels_range_without_a_reseed():
    # The earlier file re-seeded the proud, happy and calm zones every 13-15 s (near-constant
    # feature columns ran away; see walknet.features.MIN_FEATURE_STD).
    path = default_checkpoint_path()
    if not path.exists():
        pytest.skip(f"the shipped checkpoint {path} is absent")
    zones = [Descriptor(valence=v, arousal=a) for v in (1.0, 2.0, 3.0) for a in (1.0, 2.0, 3.0)]
    gen = BatchGenerator(Checkpoint.load(path), len(zones), rng=0)
    for _ in range(20 * 30):
        gen.step(zones)
    assert gen.reseeds_per_agent.tolist() == [0] * len(zones)


def _frozen_agent(batch, agent: int):
    """Patch ``batch`` so that ``agent`` repeats the last frame of its window for good."""
    real = batch._predict

    def stuck(window, frame):
        x = real(window, frame).clone()
        x[agent] = window[agent, -1]
        return x

    return stuck


def test_a_frozen_body_is_reseeded_and_the_others_walk_on(ckpt, caplog, monkeypatch):
    batch = BatchGenerator(ckpt, 3, rng=0)
    monkeypatch.setattr(batch, "_predict", _frozen_agent(batch, 1))
    window_s = batch.config.freeze_s
    with caplog.at_level(logging.WARNING, logger="walknet.generator"):
        for _ in range(int(1.5 * window_s * batch.fps)):
            batch.step([Descriptor()] * 3)
    # Frozen for a whole window, checked every quarter of one: re-seeded within 1.25 windows.
    assert batch.freezes >= 1 and batch.reseeds == batch.freezes
    assert batch.reseeds_per_agent[[0, 2]].tolist() == [0, 0]
    assert "has frozen" in caplog.text and "re-seeding" in caplog.text


def test_the_reseeded_agent_restarts_from_the_neutral_window(ckpt, monkeypatch):
    batch = BatchGenerator(ckpt, 2, rng=0)
    monkeypatch.setattr(batch, "_predict", _frozen_agent(batch, 0))
    while batch.freezes == 0:
        batch.step([Descriptor()] * 2)
    np.testing.assert_allclose(batch.window[0], ckpt.neutral_window, atol=0)


def test_without_the_watchdog_a_frozen_body_stays_frozen(ckpt, monkeypatch):
    batch = BatchGenerator(ckpt, 2, rng=0, config=GeneratorConfig(freeze_s=0.0))
    monkeypatch.setattr(batch, "_predict", _frozen_agent(batch, 0))
    for _ in range(int(3 * GeneratorConfig().freeze_s * batch.fps)):
        batch.step([Descriptor()] * 2)
    assert batch.reseeds == 0 and batch.freezes == 0
    for bad in ({"freeze_s": -1.0}, {"freeze_s": float("nan")}, {"freeze_rad": 0.0}):
        with pytest.raises(ValueError, match="freeze"):
            GeneratorConfig(**bad)


def test_the_shipped_models_walks_are_not_taken_for_frozen_ones():
    path = default_checkpoint_path()
    if not path.exists():
        pytest.skip(f"the shipped checkpoint {path} is absent")
    descs = [Descriptor(), Descriptor(valence=1.0, arousal=1.0), Descriptor(valence=3.0, arousal=3.0),
             Descriptor(function="run"), Descriptor(direction=1.0, signature="elderly")]
    batch = BatchGenerator(Checkpoint.load(path), len(descs), rng=0)
    for _ in range(int(30 * batch.fps)):
        batch.step(descs)
    assert batch.freezes == 0


def test_the_stability_check_measures_the_model_without_the_watchdog(ckpt, monkeypatch):
    import walknet.generator as generator
    from walknet.evaluation import DataRanges, StabilityConfig, check_stability
    from _model_helpers import synthetic_corpus

    seen = []
    real = generator.BatchGenerator

    class Recording(real):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            seen.append(self.config)

    monkeypatch.setattr(generator, "BatchGenerator", Recording)
    ranges = DataRanges.from_corpus(synthetic_corpus(), spec=ckpt.spec)
    check_stability(ckpt, ranges, StabilityConfig(minutes=0.05), corners=[Descriptor()],
                    generator_config=GeneratorConfig(freeze_s=2.0))
    assert [c.freeze_s for c in seen] == [0.0]
