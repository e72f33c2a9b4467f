"""Checkpoints: one safetensors file that round-trips, refuses bad files and mismatched data, and
training that is reproducible and resumable from it."""
from __future__ import annotations

import copy
import json
import struct

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import walknet.checkpoint as ckpt_mod
from walknet.checkpoint import Checkpoint, CheckpointError, CheckpointMismatch
from walknet.corpus import Corpus
from walknet.fcrbm import PARAMETER_NAMES
from walknet.synthetic import make_walk
from walknet.train import (TrainConfig, TrainingData, TrainingDiverged, epoch_order, resume, train,
                           zone_weights)

from _model_helpers import (TAKES, stopped_and_resumed, synthetic_data, tiny_model_config,
                            train_tiny)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    return path, train_tiny(path, epochs=2)


def same_weights(a: Checkpoint, b: Checkpoint) -> bool:
    return all(torch.equal(a.params[n], b.params[n]) for n in PARAMETER_NAMES)


def test_save_load_round_trip_keeps_everything(trained, tmp_path):
    path, ck = trained
    back = Checkpoint.load(path)
    assert same_weights(ck, back)
    assert back.fcrbm == ck.fcrbm
    assert back.skeleton_fingerprint == ck.skeleton_fingerprint
    assert back.feature_fingerprint == ck.feature_fingerprint
    assert back.table == ck.table
    np.testing.assert_array_equal(back.spec.mean, ck.spec.mean)
    np.testing.assert_array_equal(back.neutral_window, ck.neutral_window)
    assert back.record["epochs"] == 2 and back.record["windows"] == synthetic_data().num_windows
    assert back.record["takes"] == len(TAKES) and back.record["wall_time_s"] > 0
    last = back.record["recon_error_per_epoch"][-1]
    assert back.record["final_recon_error"] == pytest.approx(last, abs=1e-6)
    # and saving the loaded one again gives a file that loads to the same thing
    again = Checkpoint.load(back.save(tmp_path / "again.safetensors"))
    assert same_weights(again, ck) and again.record == back.record


def test_the_file_is_safetensors_with_json_metadata_and_no_pickle(trained):
    path, _ = trained
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    meta = json.loads(header["__metadata__"]["walknet"])
    assert meta["format"] == "walknet-checkpoint" and meta["skeleton"]["names"][1] == "Hips"
    assert {header[k]["dtype"] for k in header if k != "__metadata__"} <= {"F32", "U8"}
    assert b"\x80\x04\x95" not in raw  # no pickle protocol-4 frame anywhere


def test_stripped_checkpoint_is_smaller_and_cannot_be_resumed(trained, tmp_path):
    path, ck = trained
    slim = ck.stripped().save(tmp_path / "slim.safetensors")
    assert slim.stat().st_size < 0.7 * path.stat().st_size
    assert same_weights(Checkpoint.load(slim), ck)
    with pytest.raises(CheckpointError, match="no training state to resume"):
        resume(synthetic_data(), slim, progress=False)


@pytest.mark.parametrize("keep", [0, 7, 100, 0.5, -1])
def test_truncated_file_gets_a_clear_error(trained, tmp_path, keep):
    path, _ = trained
    raw = path.read_bytes()
    cut = tmp_path / "cut.safetensors"
    n = int(len(raw) * keep) if isinstance(keep, float) else (keep if keep >= 0 else len(raw) - 1)
    cut.write_bytes(raw[:n])
    with pytest.raises(CheckpointError, match="cut.safetensors: .*corrupted"):
        Checkpoint.load(cut)


def test_flipped_bytes_anywhere_are_detected(trained, tmp_path):
    path, _ = trained
    raw = bytearray(path.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    for pos in (len(raw) - 5, 8 + n + 3):  # inside the tensor data
        bad = bytearray(raw)
        bad[pos] ^= 0x40
        p = tmp_path / "flipped.safetensors"
        p.write_bytes(bytes(bad))
        with pytest.raises(CheckpointError, match="checksum"):
            Checkpoint.load(p)
    text = raw[8:8 + n].decode()
    i = text.index('"n_hidden\\": ') + len('"n_hidden\\": ')
    bad = raw[:8] + text[:i].encode() + b"9" + text[i + 1:].encode() + raw[8 + n:]
    p = tmp_path / "meta.safetensors"
    p.write_bytes(bytes(bad))
    with pytest.raises(CheckpointError, match="checksum"):
        Checkpoint.load(p)


def test_other_files_are_refused_by_name(tmp_path):
    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(other))
    with pytest.raises(CheckpointError, match="not a WalkNet checkpoint"):
        Checkpoint.load(other)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.safetensors"):
        Checkpoint.load(junk)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        Checkpoint.load(tmp_path / "missing.safetensors")


def test_a_failed_save_leaves_the_previous_file_intact(trained, tmp_path, monkeypatch):
    path, ck = trained
    target = tmp_path / "precious.safetensors"
    ck.save(target)
    before = target.read_bytes()

    def broken(tensors, filename, metadata=None):
        with open(filename, "wb") as f:
            f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_mod, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        ck.save(target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["precious.safetensors"]


def test_training_is_reproducible_for_a_seed(tmp_path):
    a = train_tiny(tmp_path / "a.safetensors", epochs=2, seed=5)
    b = train_tiny(tmp_path / "b.safetensors", epochs=2, seed=5)
    c = train_tiny(tmp_path / "c.safetensors", epochs=2, seed=6)
    assert same_weights(a, b)
    assert a.record["recon_error_per_epoch"] == b.record["recon_error_per_epoch"]
    assert not same_weights(a, c)


def test_affect_jitter_changes_training_reproducibly_and_is_validated(tmp_path):
    plain = train_tiny(tmp_path / "plain.safetensors", epochs=1, seed=5)
    a = train_tiny(tmp_path / "a.safetensors", epochs=1, seed=5, affect_jitter=0.5)
    b = train_tiny(tmp_path / "b.safetensors", epochs=1, seed=5, affect_jitter=0.5)
    assert same_weights(a, b) and not same_weights(a, plain)
    assert a.record["config"]["affect_jitter"] == 0.5
    with pytest.raises(ValueError, match="affect_jitter"):
        TrainConfig(affect_jitter=-0.1)


def test_zone_balancing_draws_every_affect_zone_equally_often_at_one():
    zones = np.array([[2, 2]] * 90 + [[3, 3]] * 9 + [[1, 1]] * 1, dtype=float)
    w = zone_weights(zones, 1.0)
    assert w.sum() == pytest.approx(1.0)
    assert [w[:90].sum(), w[90:99].sum(), w[99:].sum()] == pytest.approx([1 / 3] * 3)
    # 0.5: halfway on the log scale between the data's shares and equal shares
    half = zone_weights(zones, 0.5)
    assert half[:90].sum() / half[99:].sum() == pytest.approx(90 ** 0.5)
    order = epoch_order(3, 7, w, len(zones))
    assert len(order) == len(zones) and np.array_equal(order, epoch_order(3, 7, w, len(zones)))
    assert not np.array_equal(order, epoch_order(3, 8, w, len(zones)))
    rare = np.mean([np.isin(epoch_order(0, e, w, 100), [99]).mean() for e in range(200)])
    assert rare == pytest.approx(1 / 3, abs=0.03)


def test_balanced_training_is_reproducible_and_validated(tmp_path):
    a = train_tiny(tmp_path / "a.safetensors", epochs=1, seed=5, balance_affect=1.0)
    b = train_tiny(tmp_path / "b.safetensors", epochs=1, seed=5, balance_affect=1.0)
    assert same_weights(a, b) and a.record["config"]["balance_affect"] == 1.0
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="balance_affect"):
            TrainConfig(balance_affect=bad)


def test_rollout_pasts_come_from_the_same_take_and_never_cross_a_take_boundary():
    data = synthetic_data()
    r = 3
    seq, z, ok = data.rollout_batch(np.arange(data.num_windows), r)
    ends = data.current
    assert seq.shape == (len(ends), data.n_past + r, data.spec.num_features)
    # Every take's first r windows lack r earlier windows of their own take, the rest have them.
    firsts = np.flatnonzero(np.diff(ends, prepend=-10) != 1)
    assert len(firsts) == len(TAKES)
    for f in firsts:
        assert not ok[f:f + r].any() and ok[f + r]
    i = int(np.flatnonzero(ok.numpy())[5])
    e = ends[i]
    assert np.array_equal(seq[i].numpy(), data.frames[e - r - data.n_past:e])
    assert np.array_equal(z[i].numpy(), data.z[e - r:e])


def test_rollout_training_is_reproducible_changes_the_weights_and_is_validated(tmp_path):
    plain = train_tiny(tmp_path / "plain.safetensors", epochs=1, seed=5)
    a = train_tiny(tmp_path / "a.safetensors", epochs=1, seed=5, rollout_steps=2)
    b = train_tiny(tmp_path / "b.safetensors", epochs=1, seed=5, rollout_steps=2)
    assert same_weights(a, b) and not same_weights(a, plain)
    assert a.record["config"]["rollout_steps"] == 2
    for bad in (dict(rollout_steps=-1), dict(rollout_steps=1.5), dict(rollout_fraction=0.0),
                dict(rollout_fraction=1.5)):
        with pytest.raises(ValueError, match="rollout"):
            TrainConfig(**bad)


def test_interrupted_training_resumes_to_the_same_weights(tmp_path):
    data = synthetic_data()
    config = TrainConfig(epochs=3, batch_size=50, learning_rate=1e-2, seed=2)
    straight, saved, resumed, out = stopped_and_resumed(tmp_path, config, at=(1, 2))
    assert saved.record["complete"] is False
    position = saved.train_state["position"]
    assert position["epoch"] == 1 and position["batch"] == 2
    assert same_weights(resumed, straight)
    assert resumed.record["recon_error_per_epoch"] == pytest.approx(
        straight.record["recon_error_per_epoch"], abs=1e-12)
    # a finished run can be extended, and matches training that long from the start
    longer = resume(data, out, epochs=4, progress=False)
    assert longer.record["epochs"] == 4 and Checkpoint.load(out).record["complete"] is True
    four = train(data, tmp_path / "four.safetensors",
                 TrainConfig(**{**config.to_dict(), "epochs": 4}), tiny_model_config(data),
                 progress=False)
    assert same_weights(longer, four)


def test_training_without_a_bar_logs_every_epoch(tmp_path, caplog):
    """With progress off (a CI log, a background run) each finished epoch says how it went."""
    import logging
    import re

    caplog.set_level(logging.INFO, logger="walknet.train")
    out = tmp_path / "quiet.safetensors"
    ck = train_tiny(out, epochs=3)
    lines = [r.getMessage() for r in caplog.records
             if r.name == "walknet.train" and r.getMessage().startswith("epoch ")]
    assert [line.split(":")[0] for line in lines] == ["epoch 1/3", "epoch 2/3", "epoch 3/3"]
    logged = [float(re.search(r"reconstruction error ([0-9.]+)", line).group(1)) for line in lines]
    assert logged == pytest.approx(ck.record["recon_error_per_epoch"], abs=1e-4)
    assert all(str(out) in line for line in lines)


def test_resuming_on_other_data_names_both_fingerprints(trained, tmp_path):
    path, _ = trained
    other = Corpus.from_motions([make_walk(seconds=3.0, seed=9, speed=1.4)],
                                ["dataset-1_walk_normal_001"])
    # Same skeleton and features, other takes: the data fingerprints differ.
    data = TrainingData.from_corpus(other)
    data.spec = synthetic_data().spec
    with pytest.raises(CheckpointMismatch, match=r"other data: its data fingerprint is [0-9a-f]{16}"
                                                 r".*this corpus has [0-9a-f]{16}"):
        resume(data, path, progress=False)


def test_resuming_on_another_skeleton_names_both_fingerprints(trained):
    path, ck = trained
    motions = []
    for _, kw in TAKES:
        m = make_walk(seconds=4.0, **kw)
        sk = copy.deepcopy(m.skeleton)
        sk.offsets[sk.index("Spine")] *= 1.2  # a longer back: another skeleton, same layout
        m.skeleton = sk
        motions.append(m)
    data = TrainingData.from_corpus(Corpus.from_motions(motions, [n for n, _ in TAKES]))
    with pytest.raises(CheckpointMismatch) as err:
        resume(data, path, progress=False)
    msg = str(err.value)
    assert ck.skeleton_fingerprint in msg and data.skeleton.fingerprint() in msg


def test_divergence_is_rolled_back_with_a_halved_learning_rate(tmp_path, caplog):
    with caplog.at_level("WARNING", logger="walknet.train"):
        ck = train_tiny(tmp_path / "hot.safetensors", epochs=2, momentum_epochs=0)
        hot = train(synthetic_data(), tmp_path / "hot.safetensors",
                    TrainConfig(epochs=2, batch_size=50, learning_rate=0.5, seed=0),
                    tiny_model_config(synthetic_data()), progress=False)
    rollbacks = hot.record["divergence_rollbacks"]
    assert rollbacks and hot.record["lr_scale"] == 0.5 ** len(rollbacks)
    assert "rolled back" in caplog.text
    assert all(torch.isfinite(t).all() for t in hot.params.values())
    assert ck.record["divergence_rollbacks"] == [] and ck.record["lr_scale"] == 1.0


def test_hopeless_divergence_stops_with_a_clear_error(tmp_path):
    with pytest.raises(TrainingDiverged, match="lower --lr"):
        train(synthetic_data(), tmp_path / "x.safetensors",
              TrainConfig(epochs=1, batch_size=50, learning_rate=1e6, seed=0),
              tiny_model_config(synthetic_data()), progress=False)
