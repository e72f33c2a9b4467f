"""Small generated data and tiny trained models for the model tests (no ../shared needed)."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from walknet.corpus import Corpus
from walknet.fcrbm import FCRBMConfig
from walknet.synthetic import make_walk
from walknet.checkpoint import Checkpoint
from walknet.train import TrainConfig, TrainingData, resume, train

# Bandai-style names, so the shipped labelling table labels them (walk/run, styles, signatures).
TAKES = [
    ("dataset-1_walk_normal_001", dict(speed=1.2, turn_rate=0.0, seed=0)),
    ("dataset-2_walk-turn-right_happy_001", dict(speed=1.1, turn_rate=0.6, seed=1)),
    ("dataset-2_walk-turn-left_sad_001", dict(speed=0.9, turn_rate=-0.6, seed=2)),
    ("dataset-1_run_active_001", dict(speed=2.6, turn_rate=0.0, seed=3)),
]


@lru_cache(maxsize=None)
def synthetic_corpus(seconds: float = 4.0) -> Corpus:
    motions = [make_walk(seconds=seconds, **kw) for _, kw in TAKES]
    return Corpus.from_motions(motions, [n for n, _ in TAKES])


@lru_cache(maxsize=None)
def synthetic_data(seconds: float = 4.0) -> TrainingData:
    return TrainingData.from_corpus(synthetic_corpus(seconds))


def tiny_model_config(data: TrainingData, **kw) -> FCRBMConfig:
    base = dict(n_visible=data.spec.num_features, n_context=data.table.size, n_hidden=24,
                n_factors=32, n_past=data.n_past)
    return FCRBMConfig(**{**base, **kw})


def train_tiny(out: Path, epochs: int = 3, seed: int = 0, data: TrainingData | None = None,
               **train_kw):
    """A tiny FCRBM trained for a few epochs on the synthetic corpus; returns the Checkpoint."""
    data = data or synthetic_data()
    config = TrainConfig(epochs=epochs, batch_size=50, learning_rate=1e-2, seed=seed, **train_kw)
    return train(data, out, config, tiny_model_config(data), progress=False)


def stopped_and_resumed(tmp_path: Path, config: TrainConfig, at: tuple[int, int]):
    """Train ``config`` on the synthetic data straight through, and again stopped by Ctrl-C after
    batch at[1] of epoch at[0] (0-based) and resumed from the saved file. Returns (straight,
    the checkpoint saved at the stop, resumed, its path)."""
    import pytest

    data = synthetic_data()
    straight = train(data, tmp_path / "straight.safetensors", config, tiny_model_config(data),
                     progress=False)

    def stop(epoch, batch, err):
        if (epoch, batch) == at:
            raise KeyboardInterrupt

    out = tmp_path / "stopped.safetensors"
    with pytest.raises(KeyboardInterrupt):
        train(data, out, config, tiny_model_config(data), progress=False, on_batch=stop)
    saved = Checkpoint.load(out)
    return straight, saved, resume(data, out, progress=False), out
