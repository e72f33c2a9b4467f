"""A trained WalkNet model in one ``.safetensors`` file: weights plus everything needed to use them.

The file holds float32 tensors (the FCRBM parameters, a neutral seed window and, while training is
resumable, the optimiser's state) and one JSON document in the safetensors header under the key
``"walknet"``: the FCRBM config, the Skeleton, the FeatureSpec, the LabelTable, the training record
and the trainer's own state. Nothing is pickled, so loading a file never runs code from it.

Integrity: safetensors rejects a file whose header or data sections are cut short; a SHA-256 of
the metadata and every tensor's bytes, stored in the JSON, also catches flipped bytes anywhere.
Saving goes through a temporary file and ``os.replace``, so an interrupted save leaves the previous
file intact.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from walknet.bvh import Skeleton
from walknet.descriptor import LabelTable
from walknet.fcrbm import FCRBM, FCRBMConfig, GainBounds, PARAMETER_NAMES, check_parameters
from walknet.features import FeatureSpec

FORMAT = "walknet-checkpoint"
VERSION = 1
META_KEY = "walknet"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: unreadable, corrupted, or not a WalkNet checkpoint."""


class CheckpointMismatch(ValueError):
    """A checkpoint used with data or a request on another skeleton or feature layout."""


def default_checkpoint_path() -> Path:
    """The shipped checkpoint, trained on the Bandai-Namco walking and running takes."""
    return Path(__file__).resolve().parent / "data" / "default.safetensors"


def feature_fingerprint(spec: FeatureSpec) -> str:
    """A short hash of the feature layout (columns, which are kept, frame rate): two specs with the
    same fingerprint produce vectors whose entries mean the same thing."""
    h = hashlib.sha1()
    layout = [list(spec.columns), np.asarray(spec.keep, bool).tolist(), round(float(spec.fps), 6)]
    if spec.reference is not None:
        # Rotations relative to another reference are other numbers for the same pose.
        layout.append(np.round(spec.reference, 6).tolist())
    h.update(json.dumps(layout).encode())
    return h.hexdigest()[:16]


def check_skeleton(expected: Skeleton, got: Skeleton, what: str) -> None:
    """Raise CheckpointMismatch naming both fingerprints unless the skeletons match."""
    a, b = expected.fingerprint(), got.fingerprint()
    if a != b:
        raise CheckpointMismatch(
            f"{what} is on another skeleton: the checkpoint's skeleton has fingerprint {a} "
            f"({expected.num_joints} joints), {what} has {b} ({got.num_joints} joints)")


def check_features(expected: FeatureSpec, got: FeatureSpec, what: str) -> None:
    """Raise CheckpointMismatch naming both fingerprints unless the feature layouts match."""
    a, b = feature_fingerprint(expected), feature_fingerprint(got)
    if a != b:
        raise CheckpointMismatch(
            f"{what} has another feature layout: the checkpoint's features have fingerprint {a} "
            f"({expected.num_features} features), {what} has {b} ({got.num_features} features)")


@dataclass
class Checkpoint:
    """Everything a Generator or a resumed training run needs.

    params:         FCRBM parameters by name (float32 tensors, shapes from ``fcrbm``).
    neutral_window: (n_past, D) normalised frames from a straight, neutral training walk: the
                    generator's default seed and its recovery point after a runaway.
    record:         the JSON-able training record (takes, frames, epochs, wall time, errors).
    train_state:    the trainer's JSON-able state (None once stripped for shipping) and
    train_tensors:  its tensors (momentum buffers, RNG state), opaque to this module.
    gain_bounds:    the range of every context gain over the training descriptors
                    (:class:`walknet.fcrbm.GainBounds`), which the generator keeps descriptors
                    beyond the training labels within; None in files written before it existed.
    """

    fcrbm: FCRBMConfig
    params: dict[str, torch.Tensor]
    skeleton: Skeleton
    spec: FeatureSpec
    table: LabelTable
    neutral_window: np.ndarray
    record: dict = field(default_factory=dict)
    train_state: dict | None = None
    train_tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    gain_bounds: GainBounds | None = None

    def __post_init__(self):
        cfg = self.fcrbm
        if self.spec.num_features != cfg.n_visible:
            raise CheckpointError(f"the feature spec has {self.spec.num_features} features, the "
                                  f"FCRBM {cfg.n_visible} visible units")
        if self.table.size != cfg.n_context:
            raise CheckpointError(f"the label table has {self.table.size} entries, the FCRBM "
                                  f"{cfg.n_context} context units")
        self.neutral_window = np.asarray(self.neutral_window, dtype=np.float32)
        if self.neutral_window.shape != (cfg.n_past, cfg.n_visible):
            raise CheckpointError(f"the neutral window has shape {self.neutral_window.shape}, "
                                  f"expected {(cfg.n_past, cfg.n_visible)}")
        check_parameters(cfg, self.params)
        if self.gain_bounds is not None:
            self.gain_bounds.check(cfg)

    def model(self) -> FCRBM:
        """A fresh FCRBM holding these weights (callers may train or move it freely)."""
        return FCRBM.from_tensors(self.fcrbm, self.params)

    @property
    def skeleton_fingerprint(self) -> str:
        return self.skeleton.fingerprint()

    @property
    def feature_fingerprint(self) -> str:
        return feature_fingerprint(self.spec)

    def stripped(self) -> "Checkpoint":
        """A copy without the trainer's state: smaller, loads and generates, cannot be resumed."""
        return Checkpoint(self.fcrbm, self.params, self.skeleton, self.spec, self.table,
                          self.neutral_window, dict(self.record), gain_bounds=self.gain_bounds)

    # --- file format ----------------------------------------------------------------------------

    def _tensors(self) -> dict[str, torch.Tensor]:
        out = {f"fcrbm.{n}": self.params[n].detach().to(torch.float32).contiguous()
               for n in PARAMETER_NAMES}
        out["neutral_window"] = torch.from_numpy(np.ascontiguousarray(self.neutral_window))
        for n, t in self.train_tensors.items():
            out[f"train.{n}"] = t.detach().contiguous()
        if self.gain_bounds is not None:
            out.update({f"bounds.{n}": t for n, t in self.gain_bounds.tensors().items()})
        return out

    def save(self, path) -> Path:
        """Write atomically: a temporary file beside ``path``, then ``os.replace``."""
        path = Path(path)
        tensors = self._tensors()
        meta = {
            "format": FORMAT, "version": VERSION,
            "fcrbm": self.fcrbm.to_dict(),
            "skeleton": self.skeleton.to_dict(), "skeleton_fingerprint": self.skeleton_fingerprint,
            "features": self.spec.to_dict(), "feature_fingerprint": self.feature_fingerprint,
            "labels": self.table.to_dict(),
            "record": self.record,
            "train_state": self.train_state,
        }
        meta["sha256"] = _digest(tensors, meta)
        text = json.dumps(meta, allow_nan=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            save_file(tensors, str(tmp), metadata={META_KEY: text})
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)  # an ordinary file, whatever mode the writer created it with
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return path

    @classmethod
    def load(cls, path) -> "Checkpoint":
        """Read a checkpoint; raises FileNotFoundError, or CheckpointError saying what is wrong."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint at {path}")

        def bad(why):
            return CheckpointError(f"{path}: {why}")

        try:
            with safe_open(str(path), framework="pt") as f:
                header = f.metadata() or {}
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except (SafetensorError, OSError, RuntimeError, ValueError) as e:
            raise bad(f"not a readable .safetensors file (truncated or corrupted?): {e}") from None
        if META_KEY not in header:
            raise bad("a .safetensors file without WalkNet metadata (not a WalkNet checkpoint)")
        try:
            meta = json.loads(header[META_KEY])
        except json.JSONDecodeError as e:
            raise bad(f"its WalkNet metadata is not valid JSON ({e})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise bad(f"its metadata is not a {FORMAT!r} document")
        if meta.get("version") != VERSION:
            raise bad(f"checkpoint format version {meta.get('version')!r}; this code reads "
                      f"version {VERSION}")
        if meta.get("sha256") != _digest(tensors, {k: v for k, v in meta.items() if k != "sha256"}):
            raise bad("its contents do not match the stored checksum (the file is corrupted)")
        try:
            cfg = FCRBMConfig.from_dict(meta["fcrbm"])
            skeleton = Skeleton.from_dict(meta["skeleton"])
            spec = FeatureSpec.from_dict(meta["features"])
            table = LabelTable.from_dict(meta["labels"])
            params = {n: tensors[f"fcrbm.{n}"] for n in PARAMETER_NAMES}
            window = tensors["neutral_window"].numpy()
        except KeyError as e:
            raise bad(f"its contents lack {e}") from None
        except (TypeError, ValueError) as e:
            raise bad(f"its metadata is inconsistent: {e}") from None
        train = {k[len("train."):]: t for k, t in tensors.items() if k.startswith("train.")}
        bounds = {k[len("bounds."):]: t for k, t in tensors.items() if k.startswith("bounds.")}
        try:
            gain_bounds = GainBounds.from_tensors(bounds) if bounds else None
        except KeyError as e:
            raise bad(f"its gain bounds lack {e}") from None
        try:
            return cls(cfg, params, skeleton, spec, table, window, meta.get("record") or {},
                       meta.get("train_state"), train, gain_bounds)
        except ValueError as e:
            raise bad(str(e)) from None


def _digest(tensors: dict[str, torch.Tensor], meta: dict) -> str:
    """SHA-256 of the metadata (as JSON, without the digest itself) and every tensor's bytes."""
    h = hashlib.sha256(json.dumps(meta, allow_nan=False).encode())
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()
