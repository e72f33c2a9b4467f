"""``walknet train`` and ``walknet generate`` from the command line, on generated takes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from apps.cli import main
from walknet.bvh import read_bvh, write_bvh
from walknet.checkpoint import Checkpoint
from walknet.synthetic import make_walk

from _model_helpers import TAKES, train_tiny

TINY = ["--hidden", "16", "--factors", "16", "--batch-size", "50", "--lr", "0.01", "--no-progress"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("takes")
    for name, kw in TAKES:
        write_bvh(d / f"{name}.bvh", make_walk(seconds=3.0, **kw))
    return d


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "tiny.safetensors"
    train_tiny(path, epochs=2)
    return path


def test_the_help_shows_the_training_defaults():
    from dataclasses import asdict

    from apps.cmd_model import TRAIN_DEFAULTS
    from walknet.train import TrainConfig

    real = asdict(TrainConfig())
    assert {k: real[k] for k in TRAIN_DEFAULTS} == TRAIN_DEFAULTS


def test_train_writes_a_checkpoint_and_resume_extends_it(folder, tmp_path, capsys):
    out = tmp_path / "m.safetensors"
    argv = ["train", str(folder), "--out", str(out), "--epochs", "2", "--seed", "3", *TINY]
    assert main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    ck = Checkpoint.load(out)
    assert ck.record["epochs"] == 2 and ck.record["takes"] == len(TAKES)
    assert ck.fcrbm.n_hidden == 16 and ck.record["config"]["seed"] == 3
    assert main(["train", str(folder), "--out", str(out), "--resume", "--epochs", "3",
                 "--no-progress"]) == 0
    assert Checkpoint.load(out).record["epochs"] == 3


def test_resume_refuses_changed_settings_and_missing_files(folder, tmp_path, capsys):
    out = tmp_path / "m.safetensors"
    main(["train", str(folder), "--out", str(out), "--epochs", "1", *TINY])
    capsys.readouterr()
    assert main(["train", str(folder), "--out", str(out), "--resume", "--lr", "0.5",
                 "--no-progress"]) == 2
    assert "learning_rate saved 0.01, given 0.5" in capsys.readouterr().err
    missing = tmp_path / "none.safetensors"
    assert main(["train", str(folder), "--out", str(missing), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_init_fine_tunes_a_checkpoint_with_the_free_running_penalty(folder, tmp_path, capsys):
    base = tmp_path / "base.safetensors"
    main(["train", str(folder), "--out", str(base), "--epochs", "1", *TINY])
    out = tmp_path / "tuned.safetensors"
    assert main(["train", str(folder), "--out", str(out), "--init", str(base), "--epochs", "1",
                 "--free-weight", "1", "--free-chains", "4", "--free-steps", "2",
                 *TINY]) == 0
    ck = Checkpoint.load(out)
    assert ck.record["init"]["epochs"] == 1 and ck.record["config"]["free_weight"] == 1.0
    assert len(ck.record["free_penalty_per_epoch"]) == 1
    capsys.readouterr()
    assert main(["train", str(folder), "--out", str(out), "--init", str(base), "--resume"]) == 2
    assert "give one of them" in capsys.readouterr().err
    assert main(["train", str(folder), "--out", str(out), "--init", str(base), "--epochs", "1",
                 "--hidden", "32", "--factors", "16", "--no-progress"]) == 2
    assert "cannot change them" in capsys.readouterr().err
    assert main(["train", str(folder), "--out", str(out), "--init",
                 str(tmp_path / "none.safetensors")]) == 2
    assert "--init: no checkpoint" in capsys.readouterr().err


def test_slim_checkpoints_drop_the_optimiser_state(folder, tmp_path):
    out = tmp_path / "slim.safetensors"
    main(["train", str(folder), "--out", str(out), "--epochs", "1", "--slim", *TINY])
    assert Checkpoint.load(out).train_state is None


def test_generate_writes_a_bvh_and_the_root_path(ckpt, tmp_path, capsys):
    out, js = tmp_path / "walk.bvh", tmp_path / "walk.json"
    code = main(["generate", "--checkpoint", str(ckpt), "--seconds", "1.5", "--valence", "3",
                 "--arousal", "2.5", "--direction", "0.4",
                 "--signature", "neutral:0.5,feminine:0.5", "--function", "walk:1", "--seed", "7",
                 "--out", str(out), "--json", str(js)])
    assert code == 0 and "45 frames" in capsys.readouterr().out
    motion = read_bvh(out)
    ck = Checkpoint.load(ckpt)
    assert motion.num_frames == 45 and motion.fps == pytest.approx(30.0)
    assert motion.skeleton.names == ck.skeleton.names
    doc = json.loads(js.read_text())
    assert len(doc["root"]) == 45 and set(doc["root"][0]) == {"t", "x", "z", "yaw"}
    assert doc["descriptor"]["signature"] == {"neutral": 0.5, "feminine": 0.5}
    # the JSON path is the BVH's root path
    root = motion.translations[:, ck.skeleton.root_index()]
    xz = np.array([[r["x"], r["z"]] for r in doc["root"]])
    np.testing.assert_allclose(root[:, [0, 2]], xz, atol=1e-5)


def test_generate_records_and_can_turn_on_the_foot_lock(ckpt, tmp_path):
    roots = {}
    for flag in ([], ["--foot-lock"]):
        js = tmp_path / f"w{len(flag)}.json"
        assert main(["generate", "--checkpoint", str(ckpt), "--seconds", "2", "--out",
                     str(tmp_path / "w.bvh"), "--json", str(js), *flag]) == 0
        doc = json.loads(js.read_text())
        assert doc["generator"]["foot_lock"] is bool(flag)
        roots[bool(flag)] = np.array([[r["x"], r["z"]] for r in doc["root"]])
    # Same poses, same seed: only the lock's shifts of the root separate the two paths.
    assert roots[True].shape == roots[False].shape
    assert not np.allclose(roots[True], roots[False])


def test_generate_bounds_the_gains_unless_asked_not_to(ckpt, tmp_path):
    docs = {}
    for flag in (["--unbounded-gains"], []):
        js = tmp_path / f"g{len(flag)}.json"
        assert main(["generate", "--checkpoint", str(ckpt), "--seconds", "1", "--valence", "4",
                     "--arousal", "0", "--out", str(tmp_path / "g.bvh"), "--json", str(js),
                     *flag]) == 0
        docs[not flag] = json.loads(js.read_text())
    assert docs[False]["generator"]["bound_gains"] is False
    assert docs[True]["generator"]["bound_gains"] is True
    assert docs[True]["root"] != docs[False]["root"]


def test_generate_is_seeded(ckpt, tmp_path):
    for name in ("a", "b"):
        main(["generate", "--checkpoint", str(ckpt), "--seconds", "1", "--seed", "5",
              "--out", str(tmp_path / f"{name}.bvh")])
    assert (tmp_path / "a.bvh").read_text() == (tmp_path / "b.bvh").read_text()


@pytest.mark.parametrize("args, message", [
    (["--valence", "5"], "valence=5 is outside [0, 4]"),
    (["--signature", "pirate:1"], "unknown ['pirate']"),
    (["--signature", "neutral:x"], "weight of 'neutral' must be a number"),
    (["--signature", "neutral:1,neutral:2"], "given twice"),
    (["--seconds", "0"], "--seconds must be positive"),
])
def test_generate_refuses_bad_requests_in_one_line(ckpt, tmp_path, capsys, args, message):
    argv = ["generate", "--checkpoint", str(ckpt), "--seconds", "1", "--out",
            str(tmp_path / "w.bvh"), *args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "w.bvh").exists()


def test_clamp_accepts_out_of_range_values(ckpt, tmp_path):
    assert main(["generate", "--checkpoint", str(ckpt), "--seconds", "0.5", "--valence", "5",
                 "--clamp", "--out", str(tmp_path / "w.bvh")]) == 0


def test_a_corrupt_checkpoint_is_reported_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    assert main(["generate", "--checkpoint", str(bad), "--seconds", "1",
                 "--out", str(tmp_path / "w.bvh")]) == 2
    assert "bad.safetensors" in capsys.readouterr().err


def test_ctrl_c_saves_a_resumable_state(folder, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "stopped.safetensors"
    proc = subprocess.Popen([sys.executable, "-m", "apps.cli", "train", str(folder), "--out",
                             str(out), "--epochs", "100000", *TINY], stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 120
    while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "resumable state saved" in err
    ck = Checkpoint.load(out)
    assert ck.record["complete"] is False and ck.train_state is not None
    done = ck.train_state["position"]["epoch"] * ck.record["batches_per_epoch"] + \
        ck.train_state["position"]["batch"]
    assert done >= ck.record["batches_per_epoch"]
    assert main(["train", str(folder), "--out", str(out), "--resume", "--epochs",
                 str(ck.record["epochs"] + 1), "--no-progress"]) == 0
    assert Checkpoint.load(out).record["complete"] is True
