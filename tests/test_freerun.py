"""The free-running penalty: persistent chains anywhere in the request box, penalised for leaving
the data's feature ranges and for standing still, trained reproducibly and resumably."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from walknet.checkpoint import Checkpoint, CheckpointMismatch
from walknet.descriptor import Descriptor
from walknet.fcrbm import FCRBM, HELD_GAINS, PARAMETER_NAMES, GainBounds, generation_gains
from walknet.freerun import Envelope, FreeChains, request_box_descriptors
from walknet.train import TrainConfig, train

from _model_helpers import stopped_and_resumed, synthetic_data, tiny_model_config, train_tiny

torch.set_num_threads(1)


def same_weights(a: Checkpoint, b: Checkpoint) -> bool:
    return all(torch.equal(a.params[n], b.params[n]) for n in PARAMETER_NAMES)


def envelope(data) -> Envelope:
    return Envelope.of(data.frames, data.spans(data.n_past + 6), data.spec)


def chains_for(data, count=8, life=300, seed=0):
    rng = torch.Generator().manual_seed(seed)
    return FreeChains.start(count, life, data.table, lambda n: data.sample_windows(n, rng),
                            rng), rng


def test_the_envelope_is_the_data_range_and_its_moving_body_joints():
    data = synthetic_data()
    env = envelope(data)
    assert torch.equal(env.lo, torch.from_numpy(data.frames.min(0)))
    assert torch.equal(env.hi, torch.from_numpy(data.frames.max(0)))
    names = [data.spec.kept_columns[i] for i in env.lively.tolist()]
    assert names and all(".rot_" in n and not n.startswith("root.") for n in names)
    assert env.span == data.n_past + 6 and env.live_floor > 0
    assert torch.allclose(env.radians, torch.from_numpy(data.spec.std[env.lively.numpy()]).float())


def test_liveliness_spans_lie_within_one_take():
    data = synthetic_data()
    frames = data.frames.copy()
    frames[:, 0] = np.arange(len(frames))  # each frame names its row
    marked = dataclasses.replace(data, frames=frames)
    length = data.n_past + 4
    rows = marked.spans(length)[:, :, 0].astype(int)
    assert (np.diff(rows, axis=1) == 1).all()
    # A take's windows end from its n_past-th frame on: its first frame is n_past before the
    # first window end of each run.
    firsts = data.current[np.flatnonzero(np.diff(data.current, prepend=-10) != 1)]
    starts = firsts - data.n_past
    for r in rows:
        assert r[0] >= starts[starts <= r[-1]].max()
    assert len(rows) == len(data.current) - len(firsts) * (length - 1 - data.n_past)
    with pytest.raises(ValueError, match="consecutive"):
        data.spans(10_000)


def test_request_box_descriptors_cover_the_whole_box_and_are_valid():
    table = synthetic_data().table
    z = request_box_descriptors(table, 400, torch.Generator().manual_seed(3))
    d = [Descriptor.from_vector(row, table) for row in z]
    v = np.array([x.valence for x in d])
    a = np.array([x.arousal for x in d])
    direction = np.array([x.direction for x in d])
    assert v.min() >= 0 and v.max() <= 4 and (v < 1).any() and (v > 3).any()
    assert a.min() >= 0 and a.max() <= 4 and (a < 1).any() and (a > 3).any()
    assert direction.min() >= -1 and direction.max() <= 1 and (abs(direction) > 0.9).any()
    sig = z[:, table.signature_slice]
    assert np.allclose(sig.sum(1), 1) and (sig.max(1) == 1).any() and (sig.max(1) < 1).any()
    again = request_box_descriptors(table, 400, torch.Generator().manual_seed(3))
    assert np.array_equal(z, again)


def test_a_model_driven_out_of_range_is_penalised_and_its_gradient_pulls_it_back():
    data = synthetic_data()
    env = envelope(data)
    model = FCRBM(tiny_model_config(data), torch.Generator().manual_seed(0))
    with torch.no_grad():
        model.a += 3.0 * (env.hi - env.lo)  # every feature far above the data
    chains, rng = chains_for(data)
    start = (chains.window.clone(), chains.z.clone(), chains.age.clone())
    state = rng.get_state()
    penalty, parts = chains.penalty(model, env, 4, 300, data.table,
                                    lambda n: data.sample_windows(n, rng), rng)
    assert parts["out"] > 1.0
    penalty.backward()
    with torch.no_grad():
        for p in model.parameters():
            p -= 1e-3 * p.grad
    again = FreeChains(*(t.clone() for t in start))
    rng.set_state(state)
    lower, _ = again.penalty(model, env, 4, 300, data.table,
                             lambda n: data.sample_windows(n, rng), rng)
    assert float(lower.detach()) < float(penalty.detach())


def test_a_figure_that_stands_still_is_penalised_as_still():
    data = synthetic_data()
    env = envelope(data)
    model = FCRBM(tiny_model_config(data), random_init=False)  # predicts a constant frame
    chains, rng = chains_for(data)
    chains.window[:] = 0.0
    _, parts = chains.penalty(model, env, 6, 300, data.table,
                              lambda n: data.sample_windows(n, rng), rng)
    assert parts["still"] == pytest.approx(1.0) and parts["out"] == pytest.approx(0.0, abs=1e-6)


def test_chains_restart_from_recorded_windows_when_old_or_runaway():
    data = synthetic_data()
    env = envelope(data)
    model = FCRBM(tiny_model_config(data), torch.Generator().manual_seed(0))
    chains, rng = chains_for(data, count=3, life=10)
    chains.age[:] = torch.tensor([10, 2, 2])
    chains.window[2] = float("nan")
    z_before = chains.z.clone()
    penalty, _ = chains.penalty(model, env, 3, 10, data.table,
                                lambda n: data.sample_windows(n, rng), rng)
    assert torch.isfinite(penalty)
    assert chains.age.tolist() == [3, 5, 3]
    assert not torch.equal(chains.z[0], z_before[0]) and torch.equal(chains.z[1], z_before[1])
    assert torch.isfinite(chains.window).all()


def test_free_running_training_is_reproducible_recorded_and_changes_the_weights(tmp_path):
    plain = train_tiny(tmp_path / "plain.safetensors", epochs=1, seed=4)
    a = train_tiny(tmp_path / "a.safetensors", epochs=2, seed=4, free_weight=1.0, free_chains=4,
                   free_steps=2, free_life=20)
    b = train_tiny(tmp_path / "b.safetensors", epochs=2, seed=4, free_weight=1.0, free_chains=4,
                   free_steps=2, free_life=20)
    assert same_weights(a, b) and not same_weights(a, plain)
    history = a.record["free_penalty_per_epoch"]
    assert len(history) == 2 and set(history[0]) == {"out", "still"}
    assert plain.record["free_penalty_per_epoch"] == []
    for bad in (dict(free_weight=-1.0), dict(free_weight=float("nan")), dict(free_chains=0),
                dict(free_steps=0), dict(free_life=0)):
        with pytest.raises(ValueError, match="free_"):
            TrainConfig(**bad)


def test_interrupted_free_running_training_resumes_to_the_same_weights(tmp_path):
    config = TrainConfig(epochs=2, batch_size=50, learning_rate=1e-2, seed=2, free_weight=0.5,
                         free_chains=4, free_steps=2, free_life=15)
    straight, saved, resumed, _ = stopped_and_resumed(tmp_path, config, at=(1, 1))
    assert "chains.window" in saved.train_tensors
    assert same_weights(resumed, straight)


def test_fine_tuning_starts_from_the_checkpoint_and_records_it(tmp_path):
    data = synthetic_data()
    base = train_tiny(tmp_path / "base.safetensors", epochs=2, seed=1)
    still = train(data, tmp_path / "still.safetensors",
                  TrainConfig(epochs=1, batch_size=50, learning_rate=1e-12, seed=3), None,
                  progress=False, init=base)
    assert all(torch.allclose(still.params[n], base.params[n], atol=1e-6)
               for n in PARAMETER_NAMES)
    assert still.record["init"]["epochs"] == 2
    assert still.record["init"]["config"] == base.record["config"]
    with pytest.raises(CheckpointMismatch, match="architecture"):
        train(data, tmp_path / "x.safetensors", TrainConfig(epochs=1),
              tiny_model_config(data, n_hidden=12), progress=False, init=base)


def test_generation_gains_hold_every_gain_and_the_coupling_as_the_generator_does():
    data = synthetic_data()
    model = FCRBM(tiny_model_config(data), torch.Generator().manual_seed(0))
    table = data.table
    affect = [table.valence_index, table.arousal_index]
    inside = torch.from_numpy(Descriptor(valence=2.0, arousal=2.5).to_vector(table))
    beyond = torch.from_numpy(Descriptor(valence=0.0, arousal=4.0).to_vector(table))
    z = torch.stack([inside, beyond]).float()
    raw = model.gains(z)
    same, moved, held = generation_gains(model, z)
    assert all(torch.equal(a, b) for a, b in zip(same, raw)) and not held
    assert moved.tolist() == [0, 0]
    # Bounds of the inside descriptor alone: every gain of every row becomes that row's.
    bounds = GainBounds.of(model, z[:1])
    bounded, moved, _ = generation_gains(model, z, bounds)
    assert all(torch.equal(b[1], b[0]) for b in bounded) and moved[0] == 0 and moved[1] > 0
    # The hold: the row beyond the labels' affect takes HELD_GAINS at valence 1, arousal 3 and
    # keeps its own past gains; the row inside keeps all of its own.
    gains, _, held = generation_gains(model, z, None, (affect, 1.0, 3.0))
    clamped = z[1].clone()
    clamped[affect] = torch.tensor([1.0, 3.0])
    at_labels = model.gains(clamped[None])
    assert held
    for name in gains._fields:
        got = getattr(gains, name)
        assert torch.equal(got[0], getattr(raw, name)[0])
        want = getattr(at_labels if name in HELD_GAINS else raw, name)[-1]
        assert torch.allclose(got[1], want)


def test_chains_run_as_generated_step_under_the_generators_gains():
    data = synthetic_data()
    env = envelope(data)
    model = FCRBM(tiny_model_config(data), torch.Generator().manual_seed(0))
    chains, rng = chains_for(data, count=4)
    # Bounds from one descriptor alone make every chain's gains that descriptor's: run as
    # generated, the chains step as if they all had it.
    z0 = chains.z[:1].clone()
    start = (chains.window.clone(), chains.z.clone(), chains.age.clone())
    state = rng.get_state()
    bounded = FreeChains(*(t.clone() for t in start), bounds=GainBounds.of(model, z0))
    _, parts = bounded.penalty(model, env, 3, 300, data.table,
                               lambda n: data.sample_windows(n, rng), rng, as_generated=True)
    rng.set_state(state)
    as_z0 = FreeChains(start[0].clone(), z0.repeat(4, 1), start[2].clone())
    _, parts_z0 = as_z0.penalty(model, env, 3, 300, data.table,
                                lambda n: data.sample_windows(n, rng), rng)
    assert torch.allclose(bounded.window, as_z0.window, atol=1e-5)
    assert parts == pytest.approx(parts_z0, abs=1e-5)
    rng.set_state(state)
    raw = FreeChains(*(t.clone() for t in start))
    raw.penalty(model, env, 3, 300, data.table, lambda n: data.sample_windows(n, rng), rng)
    assert not torch.allclose(raw.window, bounded.window, atol=1e-3)


def test_training_with_chains_as_generated_keeps_their_bounds_and_resumes_exactly(tmp_path):
    config = TrainConfig(epochs=2, batch_size=50, learning_rate=1e-2, seed=2, free_weight=0.5,
                         free_chains=4, free_steps=2, free_life=15, free_as_generated=True)
    straight, saved, resumed, _ = stopped_and_resumed(tmp_path, config, at=(1, 1))
    assert "chains.bounds.lo.gW" in saved.train_tensors
    assert same_weights(resumed, straight)
    raw = train_tiny(tmp_path / "raw.safetensors", epochs=2, seed=2, free_weight=0.5,
                     free_chains=4, free_steps=2, free_life=15)
    assert not same_weights(raw, straight)
    assert straight.record["config"]["free_as_generated"] is True
    with pytest.raises(ValueError, match="free_as_generated"):
        TrainConfig(free_as_generated=1)
