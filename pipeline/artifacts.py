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
RETRAIN = "train again with `dimwam train DIR --out NEW`"
REFIT = "refit it with `dimwam encode DIR --force`"


def damaged_checkpoint(file: Path, problem: str, remake: str = RETRAIN) -> DimwamError:
    """The one-line refusal of a checkpoint file that does not load: which file, what is wrong, what to do.
    `atomic_dir` keeps the previous checkpoint only while a save is under way (CKPT.old between its two
    renames), so that copy is offered when a save was interrupted there, and retraining otherwise."""
    ckpt = file.parent
    old = ckpt.with_name(ckpt.name + ".old")
    keep = (f"the previous checkpoint is kept in {old} (a save was interrupted): move it to {ckpt}" if old.is_dir()
            else f"no earlier copy is kept (each save replaces {ckpt}): {remake}")
    return DimwamError(f"checkpoint file {file} {problem}; {keep}".replace("\n", " "))


def read_json(file: Path, lines: bool = False, remake: str = RETRAIN):
    """An artifact's JSON file (or JSON-lines file, a list), refusing an unreadable one as damaged."""
    try:
        text = Path(file).read_text()
        return [json.loads(ln) for ln in text.splitlines() if ln] if lines else json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise damaged_checkpoint(Path(file), f"cannot be read ({type(exc).__name__}: {exc})", remake) from None


def load_weights(model, path: Path, remake: str = RETRAIN) -> None:
    """Load checkpoint dir `path`'s weights.safetensors into `model`, refusing in one line (`damaged_checkpoint`)
    a file that does not parse (truncated) or weights that do not fit the model its config.json describes."""
    file = Path(path) / "weights.safetensors"
    try:
        state = load_file(str(file))
    except Exception as exc:  # noqa: BLE001 - safetensors raises SafetensorError, OSError, ...
        raise damaged_checkpoint(file, f"cannot be read ({type(exc).__name__}: {exc})", remake) from None
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1].strip()[:160]
        raise damaged_checkpoint(file, f"does not match the model config.json describes ({first})", remake) from None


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
    meta = read_json(cfg_file, remake=REFIT)
    try:
        c = meta["config"]
        model = ImageAutoencoder(EncoderConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in c.items()}))
    except (DimwamError, TypeError, KeyError, ValueError, AttributeError) as exc:
        raise damaged_checkpoint(cfg_file, f"does not describe an encoder ({type(exc).__name__}: {exc})", REFIT) from None
    load_weights(model, path, REFIT)
    model.freeze()
    if model.encoder_id != meta["encoder_id"]:
        raise DimwamError(f"{path}: weights do not match the recorded encoder id; the encoder is damaged, refit it")
    return model


