"""Encode throughput (issue 5): frames/s of `dimwam encode`'s batched path against encoding one frame at a time.

    python bench/encode.py [--frames 512] [--preset default] [--threads 1]

An untrained autoencoder of the preset's shape is enough: the cost does not depend on the weights. Both arms run
in this process on the same random frames; the ratio is printed last (absolute times drift on shared machines).
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from dimwam.config import get_preset
    from dimwam.encoder import ImageAutoencoder
    from pipeline.encode import CHUNK

    cfg = get_preset(args.preset).encoder
    model = ImageAutoencoder(cfg).freeze()
    x = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (args.frames, 2, cfg.image_size, cfg.image_size, 3),
                                                           dtype=np.uint8))  # (N, V, H, W, 3)
    model.encode(x[:4])  # warm-up
    t = time.perf_counter()
    for a in range(0, len(x), CHUNK):
        model.encode(x[a:a + CHUNK])
    batched = time.perf_counter() - t
    n1 = min(len(x), 128)
    t = time.perf_counter()
    for i in range(n1):
        model.encode(x[i:i + 1])
    single = (time.perf_counter() - t) * len(x) / n1
    print(f"preset {args.preset}: {cfg.image_size} px, 2 cameras, {args.threads} thread(s), load {os.getloadavg()[0]:.1f}")
    print(f"one frame at a time : {len(x) / single:8.1f} frames/s")
    print(f"batched ({CHUNK}/call)  : {len(x) / batched:8.1f} frames/s")
    print(f"ratio batched / one at a time: {single / batched:.2f}x")


if __name__ == "__main__":
    main()
