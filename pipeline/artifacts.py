"""Saving and loading the project's torch artifacts: the fitted encoder and training checkpoints.

Every artifact is a directory holding `weights.safetensors` plus a `config.json` with the resolved config
beside it, written to a temporary sibling and renamed into place, so a crash never leaves
a half-written artifact under the final name.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict
from pathlib import Path

from safetensors.torch import load_file, save_file

from pipeline.errors import DimwamError

ENCODER_DIR = "encoder"


def atomic_dir(final: Path):
    """Context manager: yields a temp dir that replaces `final` (atomically, by rename) on success."""
    class _Ctx:
        def __enter__(self):
            self.tmp = final.with_name(final.name + ".tmp")
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp.mkdir(parents=True)
            return self.tmp

        def __exit__(self, exc_type, exc, tb):
            if exc_type is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
                return False
            old = final.with_name(final.name + ".old")
            if final.exists():
                shutil.rmtree(old, ignore_errors=True)
                os.rename(final, old)
            os.rename(self.tmp, final)
            shutil.rmtree(old, ignore_errors=True)
            return False
    return _Ctx()


def save_encoder(model, path: Path, extra: dict | None = None) -> Path:
    path = Path(path)
    with atomic_dir(path) as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "weights.safetensors"))
        (tmp / "config.json").write_text(json.dumps({"kind": "ImageAutoencoder", "config": asdict(model.cfg),
                                                     "encoder_id": model.encoder_id, **(extra or {})}, indent=1))
    return path


def load_encoder(path: Path):
    from dimwam.encoder import EncoderConfig, ImageAutoencoder

    path = Path(path)
    cfg_file, weights = path / "config.json", path / "weights.safetensors"
    if not cfg_file.exists() or not weights.exists():
        raise DimwamError(f"{path} is not a fitted encoder (needs config.json and weights.safetensors); "
                          "run `dimwam encode DIR` to fit one")
    meta = json.loads(cfg_file.read_text())
    c = meta["config"]
    model = ImageAutoencoder(EncoderConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in c.items()}))
    model.load_state_dict(load_file(str(weights)))
    model.freeze()
    if model.encoder_id != meta["encoder_id"]:
        raise DimwamError(f"{path}: weights do not match the recorded encoder id; the encoder is damaged, refit it")
    return model


