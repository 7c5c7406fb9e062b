"""Visual latents for every stored frame (`dimwam encode`, issue 5).

LingBot-VA encodes frames with the frozen Wan2.2 VAE; here the encoder is a small autoencoder fitted on the
datasets' own frames (dimwam/encoder.py) — or any fitted encoder given with `--encoder`, so that several
datasets share one latent space. Latents are written into each store as the frame array `latent`
(F, V, C, h, w) with the encoder's id in the store attributes; the store records the id last, so a crash
mid-way leaves no latents rather than partial ones.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from pipeline.artifacts import ENCODER_DIR, load_encoder, save_encoder
from pipeline.dataset import open_stores, store_path
from pipeline.errors import DimwamError
from pipeline.store import LATENT, EpisodeStore

# Autoencoder fitting steps per preset (batch 32): debug is for tests; default (~0.25-0.7 s a step on 2 shared
# cores, measured) reconstructs 64 px scenes well
# enough for the blocks and lamps to stay visible (PSNR printed by `dimwam encode`).
FIT_STEPS = {"debug": 30, "default": 600, "paper": 4000}
MAX_FIT_FRAMES = 20000  # frames held in memory for fitting (~250 MB at 64 px)
CHUNK = 256  # frames per encode batch


def _frames(store: EpisodeStore, start: int, stop: int) -> np.ndarray:
    cams = list(store.attrs["cameras"])
    return np.stack([store.read(f"image_{c}", start, stop) for c in cams], axis=1)  # (n, V, H, W, 3)


def fit_frames(stores: list[EpisodeStore], limit: int = MAX_FIT_FRAMES, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    per = max(1, limit // len(stores))
    out = []
    for s in stores:
        idx = np.sort(rng.choice(s.n_frames, size=min(per, s.n_frames), replace=False))
        x = _frames(s, 0, s.n_frames)[idx] if s.n_frames <= 2 * per else np.stack([_frames(s, i, i + 1)[0] for i in idx])
        out.append(x)
    return np.concatenate(out)


def encode_datasets(dirs: list[Path], preset: str = "default", encoder: Path | None = None, force: bool = False,
                    progress: Callable[[int], None] | None = None, log: Callable[[str], None] = print,
                    on_plan: Callable[[int], None] | None = None,
                    fit_progress: Callable[[int, int, float], None] | None = None) -> dict:
    """Fit (or reuse) the encoder, then write latents into every store that lacks this encoder's. `on_plan(n)` runs
    once the encoder is ready, with the number of frames still to encode; `progress(k)` after each k encoded.
    While fitting, `fit_progress(step, steps, mse)` runs after every step (a bar); without it, `log` prints a line
    every tenth of the fit."""
    from dimwam.encoder import ImageAutoencoder, fit

    from dimwam.config import get_preset

    enc_cfg = get_preset(preset).encoder
    fit_steps = FIT_STEPS.get(preset, FIT_STEPS["default"])
    stores = open_stores(dirs, need_latents=False)
    stores = [EpisodeStore.open(s.path, mode="a") for s in stores]
    sizes = {int(s.attrs["image_size"]) for s in stores}
    cams = {tuple(s.attrs["cameras"]) for s in stores}
    if len(sizes) > 1 or len(cams) > 1:
        raise DimwamError(f"datasets differ in image size {sorted(sizes)} or cameras {sorted(cams)}; encode them separately")
    size = sizes.pop()
    enc_path = Path(encoder) if encoder is not None else store_path(dirs[0]).parent / ENCODER_DIR
    fitted = None
    if encoder is not None or (enc_path.exists() and not force):
        model = load_encoder(enc_path)
        if model.cfg.image_size != size:
            raise DimwamError(f"encoder {enc_path} takes {model.cfg.image_size} px images, the data has {size} px; "
                              "fit one for this data with `dimwam encode DIR --force`")
        log(f"using encoder {enc_path} ({model.encoder_id})")
    else:
        if enc_cfg.image_size != size:
            raise DimwamError(f"preset {preset!r} expects {enc_cfg.image_size} px images but the data has {size} px; "
                              f"collect with --image-size {enc_cfg.image_size} or pick the matching --preset")
        frames = fit_frames(stores)
        model = ImageAutoencoder(enc_cfg)
        log(f"fitting encoder on {len(frames)} frames x {frames.shape[1]} cameras ({fit_steps} steps)")
        if fit_progress is not None:
            fitted = fit(model, frames, fit_steps, log=lambda step, loss: fit_progress(step + 1, fit_steps, loss),
                         log_every=1)
        else:
            fitted = fit(model, frames, fit_steps, log=lambda step, loss: log(f"fit step {step}/{fit_steps}: mse {loss:.4f}"),
                         log_every=max(1, fit_steps // 10))
        save_encoder(model, enc_path, {"fitted_on": [str(s.path) for s in stores], "preset": preset,
                                       "psnr": fitted.get("psnr")})
        log(f"saved encoder {enc_path} ({model.encoder_id})")
    model.freeze()
    report = {"encoder": str(enc_path), "encoder_id": model.encoder_id, "stores": {}}
    done = {s.path: s.has(LATENT) and s.attrs.get("encoder_id") == model.encoder_id and not force for s in stores}
    stale = {s.path: [] if force else _redo_only(s, model.encoder_id) for s in stores}
    todo = {s.path: sum(len(range(*s.frame_slice(i).indices(s.n_frames))) for i in stale[s.path]) if stale[s.path]
            else 0 if done[s.path] else s.n_frames for s in stores}
    if on_plan is not None:
        on_plan(sum(todo.values()))

    def encoded(s: EpisodeStore, a: int, b: int) -> np.ndarray:
        z = model.encode(torch.from_numpy(_frames(s, a, b))).numpy().astype(np.float32)  # (n, V, C, h, w)
        if progress:
            progress(b - a)
        return z

    for s in stores:
        if done[s.path]:
            log(f"{s.path}: latents from this encoder already present; nothing to do (--force re-encodes)")
            report["stores"][str(s.path)] = "skipped"
            continue
        if stale[s.path]:
            s.rewrite_frame_rows(LATENT, stale[s.path], lambda a, b, s=s: encoded(s, a, b))
            report["stores"][str(s.path)] = f"re-encoded {len(stale[s.path])} repaired episodes"
            log(f"{s.path}: {todo[s.path]} frames of the repaired episodes {stale[s.path]} re-encoded")
            continue

        def chunks(s=s):
            for a in range(0, s.n_frames, CHUNK):
                yield encoded(s, a, min(a + CHUNK, s.n_frames))

        s.write_frame_array(LATENT, chunks(), {"encoder_id": model.encoder_id, "encoder_path": str(enc_path.resolve())})
        report["stores"][str(s.path)] = psnr(model, s)
        log(f"{s.path}: {s.n_frames} frames encoded, reconstruction PSNR {report['stores'][str(s.path)]:.1f} dB")
    return report


def _redo_only(store: EpisodeStore, encoder_id: str) -> list[int]:
    """The episodes whose latents alone need encoding after `dimwam collect --repair` marked them stale; none
    (encode everything) if the store's latents are from another encoder or episodes were appended since."""
    stale = store.stale(LATENT)
    if not stale or store.attrs.get("encoder_id") != encoder_id or store.array(LATENT).shape[0] != store.n_frames:
        return []
    return stale


def psnr(model, store: EpisodeStore, n: int = 256) -> float:
    """Reconstruction PSNR (dB) on up to n evenly spaced frames of the store."""
    idx = np.linspace(0, store.n_frames - 1, min(n, store.n_frames)).astype(int)
    x = np.stack([_frames(store, i, i + 1)[0] for i in idx])  # (n, V, H, W, 3)
    y = model.decode(model.encode(torch.from_numpy(x))).numpy()
    mse = np.mean((x.astype(np.float64) - y.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-10)))
