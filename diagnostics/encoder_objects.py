"""Does the fitted image autoencoder keep the small things that matter (block, arm), or only the table?

    python diagnostics/encoder_objects.py data/pbb-heldout [--encoder data/pbb/encoder] [--frames 400]

Per camera, over frames of the dataset's bags (use demonstrations the encoder was not fitted on): PSNR of the
reconstruction over all pixels, and over the "foreground" pixels only, those that differ from the per-pixel
median over the frames by more than --threshold (summed over RGB, 0..765): what moves or changes between
episodes (arm, blocks), not the static table. The ratio of foreground to overall mean squared error says how much
worse the encoder does where the task's information is (1: as well as on the background).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def psnr(mse: float) -> float:
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("--encoder", default=None, help="encoder dir (default: DATA/encoder)")
    ap.add_argument("--frames", type=int, default=400, help="frames per camera, spread over the bags")
    ap.add_argument("--threshold", type=int, default=60)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from pipeline.artifacts import load_encoder
    from pipeline.bag import BagReader, decode_image

    enc = load_encoder(Path(args.encoder or Path(args.data) / "encoder"))
    bags = sorted(p for p in (Path(args.data) / "bags").iterdir() if p.is_dir())
    images: dict[str, list[np.ndarray]] = {}
    for bag in bags:
        for topic, _, msg in BagReader(bag).messages():
            if topic.startswith("/camera/") and topic.endswith("/compressed"):
                images.setdefault(topic.split("/")[2], []).append(decode_image(msg))
    for cam, ims in sorted(images.items()):
        pick = np.linspace(0, len(ims) - 1, min(args.frames, len(ims))).astype(int)
        x = np.stack([ims[i] for i in pick])  # (n, H, W, 3) uint8
        with torch.no_grad():
            rec = np.concatenate([np.asarray(enc.decode(enc.encode(torch.from_numpy(x[i:i + 64]))))
                                  for i in range(0, len(x), 64)])
        if rec.shape[-1] != 3:
            rec = rec.transpose(0, 2, 3, 1)
        err = (rec.astype(np.float64) - x) ** 2  # (n, H, W, 3)
        fg = np.abs(x.astype(np.int32) - np.median(x, axis=0).astype(np.int32)).sum(-1) > args.threshold  # (n, H, W)
        overall, fore = err.mean(), err[fg].mean()
        print(f"{cam}: {len(x)} frames {x.shape[1]}x{x.shape[2]}, foreground {fg.mean():.1%} of pixels; PSNR "
              f"overall {psnr(overall):.1f} dB, foreground {psnr(fore):.1f} dB")
        print(f"ratio {cam}: foreground / overall MSE = {fore / overall:.1f}x (1: objects kept as well as the table)")


if __name__ == "__main__":
    main()
