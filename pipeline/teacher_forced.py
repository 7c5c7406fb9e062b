"""Shared by the offline diagnostics (diagnostics/): checkpoints run on demonstrations, teacher-forced, one
decision at a time.

The streaming policy observes a demonstration's real latent frames and executed actions one segment at a time
(as in closed loop, but never off the demonstration) and predicts after each observation.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch


def parser(episodes: int, segments: int, segments_help: str | None = None) -> argparse.ArgumentParser:
    """The offline diagnostics' shared arguments: DATA CKPTS..., --episodes, --segments, and how to predict
    (--noise-scale, --no-action-history, as `dimwam replay`); `predict_args` turns them into `decisions` options."""
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--episodes", type=int, default=episodes)
    ap.add_argument("--segments", type=int, default=segments, help=segments_help)
    ap.add_argument("--noise-scale", type=float, default=1.0, help="as `dimwam replay --noise-scale` (0: the chunk "
                    "integrated from the noise's centre)")
    ap.add_argument("--no-action-history", action="store_true", help="predict without the executed actions, as "
                    "`dimwam replay --no-action-history` (models trained with action-history dropout)")
    return ap


def predict_args(args) -> dict:
    return {"action_history": False if args.no_action_history else None, "noise_scale": args.noise_scale}


def checkpoints_on(data: str, ckpts, episodes: int):
    """Per checkpoint dir: (name, model, step, the first `episodes` demonstrations of data at its frame rate)."""
    from pipeline.dataset import load_episodes, open_stores
    from pipeline.training import load_model

    torch.set_num_threads(1)
    for ck in ckpts:
        model, _, run, step = load_model(Path(ck))
        n = run.frame_subsample[next(iter(run.frame_subsample))]
        stores = open_stores([data])
        seen = {s.attrs.get("encoder_id") for s in stores}
        if run.encoder_id is not None and seen != {run.encoder_id}:  # another encoder's latents mean nothing to it
            raise SystemExit(f"{ck} was trained on latents of encoder {run.encoder_id}, {data} holds {sorted(map(str, seen))}; "
                             f"encode it with that one: `dimwam encode {data} --encoder ENCODER --force`")
        yield ck, model, step, load_episodes(stores, frame_subsample=lambda tmc: n)[:episodes]


def decisions(model, episode, segments: int, action_history=None, start: int = 0, seed: int = 0, **predict):
    """Yield (k, latents, actions) of `StreamingPolicy.predict(**predict)` after real frame k, start <= k <
    segments (the frames before `start` are observed without predicting); action_history as
    `WorldActionModel.stream`'s; the noise from a generator seeded with `seed` (the same for every episode)."""
    J = model.cfg.backbone.actions_per_segment
    pol, g = model.stream(episode.instruction, 1, action_history), torch.Generator().manual_seed(seed)
    for k in range(min(episode.latents.shape[0] - 1, segments)):
        pol.observe(episode.latents[k][None], None if k == 0 else episode.actions[(k - 1) * J:k * J][None])
        if k >= start:
            lat, act, _ = pol.predict(generator=g, **predict)
            yield k, lat, act
