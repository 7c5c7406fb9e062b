"""Fit an image autoencoder with a detail-weighted loss, for diagnostics/encoder_objects.py to compare with the default.

    python diagnostics/encoder_refit.py data/pbb --out data/encoders/detail20 --detail-weight 20 [--steps 600]
    python diagnostics/encoder_objects.py data/pbb-heldout --encoder data/encoders/detail20
    python diagnostics/encoder_refit.py data/pbb --out data/encoders/c32 --detail-weight 0 --latent-channels 32

Same frames (`pipeline.encode.fit_frames`), architecture and steps as `dimwam encode` on the default preset; only
the loss differs (`dimwam.encoder.detail_weights`), and optionally the number of latent channels. Saved like a
`dimwam encode` encoder, so `dimwam encode DIR --encoder OUT --force` can use it.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--detail-weight", type=float, default=20.0)
    ap.add_argument("--steps", type=int, default=None, help="default: what `dimwam encode` uses for the preset")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--latent-channels", type=int, default=None, help="default: the preset's")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from dimwam.config import get_preset
    from dimwam.encoder import ImageAutoencoder, fit
    from pipeline.artifacts import save_encoder
    from pipeline.dataset import open_stores
    from pipeline.encode import FIT_STEPS, fit_frames

    frames = fit_frames(open_stores(args.data, need_latents=False))
    steps = args.steps or FIT_STEPS.get(args.preset, FIT_STEPS["default"])
    cfg = get_preset(args.preset).encoder
    model = ImageAutoencoder(replace(cfg, latent_channels=args.latent_channels or cfg.latent_channels))
    t = time.perf_counter()
    out = fit(model, frames, steps, detail_weight=args.detail_weight)
    save_encoder(model, Path(args.out), {"detail_weight": args.detail_weight})
    print(f"{args.out}: {steps} steps on {len(frames)} frames in {time.perf_counter() - t:.0f} s, "
          f"PSNR {out['psnr']:.1f} dB (detail weight {args.detail_weight}, {model.cfg.latent_channels} latent channels)")


if __name__ == "__main__":
    main()
