"""Can the task's deciding variable be read back from an encoder's latents? A linear probe, per camera.

    python diagnostics/encoder_probe.py data/pbb data/pbb-heldout --encoder data/pbb/encoder data/encoders/plain4000

For every episode, the first --frames latent frames (before the arm has moved the block), one feature vector per
frame; a ridge regression (closed form, lambda chosen on the training folds) to the memory variable's one-hot (or,
with --variable, another discrete field of the variant) and, where the task has one, to the block's start
position (mat centre + jitter). Cross-validated by episode (--folds), so near-identical frames of one episode
never sit on both sides. Printed per feature set: the choice accuracy against chance, and the position error
(cm, root mean square) against predicting the mean position.
The same probe on the raw pixels, average-pooled to the latents' grid and at full size, is the baseline measured
in the same run: an encoder that keeps the block should come close to the pixels.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def ridge_cv(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int, lams=(1e-2, 1e-1, 1, 10, 100, 1e3)):
    """Out-of-fold predictions of y (n, k) from x (n, d); folds over groups; lambda picked by an inner split."""
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    ug = np.unique(groups)
    fold_of = {g: i % folds for i, g in enumerate(np.random.default_rng(0).permutation(ug))}
    f = np.array([fold_of[g] for g in groups])
    pred = np.zeros_like(y)

    def fit(xa, ya, lam):
        mu = ya.mean(0)
        xa1 = xa - xa.mean(0)
        # dual form: d may exceed n
        k = xa1 @ xa1.T
        alpha = np.linalg.solve(k + lam * len(xa) * np.eye(len(xa)), ya - mu)
        w = xa1.T @ alpha
        return lambda xb: (xb - xa.mean(0)) @ w + mu

    for i in range(folds):
        tr, te = f != i, f == i
        inner = f[tr] == (i + 1) % folds  # one training fold validates lambda
        best = min(lams, key=lambda lam: ((fit(x[tr][~inner], y[tr][~inner], lam)(x[tr][inner]) - y[tr][inner]) ** 2).mean())
        pred[te] = fit(x[tr], y[tr], best)(x[te])
    return pred


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data", nargs="+", help="encoded or not: images are read from the zarr")
    ap.add_argument("--encoder", nargs="+", required=True, help="encoder dirs to compare")
    ap.add_argument("--frames", type=int, default=4, help="first latent frames per episode")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--variable", help="probe this discrete field of the episode's variant instead of the memory "
                    "variable, e.g. target_slot (observe_and_pick_up: where the shown colour stands)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from pipeline.artifacts import load_encoder
    from pipeline.dataset import open_stores
    from pipeline.tasks.put_back_block import MATS

    stores = open_stores(args.data, need_latents=False)
    images, groups, choice, pos, cams = [], [], [], [], None
    for s in stores:
        cams = sorted(k[len("image_"):] for k in s.frame_keys if k.startswith("image_"))
        for e, info in enumerate(s.infos()):
            fs = s.frame_slice(e)
            t = min(args.frames, fs.stop - fs.start)
            images.append(np.stack([s.read(f"image_{c}", fs.start, fs.start + t) for c in cams], 1))  # (t, V, H, W, 3)
            groups += [f"{s.path}:{e}"] * t
            choice += [info["value"] if args.variable is None else int(info["variant"][args.variable])] * t
            if info["task"] == "put_back_block":
                v = info["variant"]
                pos += [np.array(MATS[v["start_mat"]]) + v["jitter"]] * t
    x = np.concatenate(images)  # (n, V, H, W, 3) uint8
    groups = np.array(groups)
    n_choices = max(choice) + 1
    onehot = np.eye(n_choices)[choice]
    pos = np.array(pos) if pos else None
    print(f"{len(np.unique(groups))} episodes x {args.frames} frames, cameras {cams}, {n_choices} choices "
          f"(chance {1 / n_choices:.0%})")
    if pos is not None:
        print(f"position: predicting the mean is off by {100 * np.sqrt(((pos - pos.mean(0)) ** 2).sum(1).mean()):.1f} cm")

    def report(name, feats):  # feats: (n, V, d)
        for vi, view in [(i, c) for i, c in enumerate(cams)] + [(None, "+".join(cams))]:
            f = feats.reshape(len(feats), -1) if vi is None else feats[:, vi].reshape(len(feats), -1)
            acc = (ridge_cv(f, onehot, groups, args.folds).argmax(1) == np.array(choice)).mean()
            line = f"{name:>28s} {view:>10s}: choice {acc:6.1%}"
            if pos is not None:
                p = ridge_cv(f, pos, groups, args.folds)
                line += f", position {100 * np.sqrt(((p - pos) ** 2).sum(1).mean()):.1f} cm"
            print(line, flush=True)

    xf = torch.from_numpy(x).float().permute(0, 1, 4, 2, 3)  # (n, V, 3, H, W)
    report("pixels, full", xf.reshape(len(x), len(cams), -1).numpy())
    for enc_dir in args.encoder:
        enc = load_encoder(Path(enc_dir))
        g = enc.cfg.latent_size
        pooled = torch.nn.functional.adaptive_avg_pool2d(xf.flatten(0, 1), g).reshape(len(x), len(cams), -1)
        if enc_dir == args.encoder[0]:
            report(f"pixels, pooled to {g}x{g}", pooled.numpy())
        with torch.no_grad():
            z = torch.cat([enc.encode(torch.from_numpy(x[i:i + 64].reshape(-1, *x.shape[2:])))
                           for i in range(0, len(x), 64)])
        report(f"latents {Path(enc_dir).name}", z.reshape(len(x), len(cams), -1).numpy())


if __name__ == "__main__":
    main()
