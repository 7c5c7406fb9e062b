"""Training data from one or more zarr stores: episodes as segments of (latent frame, 4 actions).

Frame k of an episode is rendered at step k·stride (the observation before action k·stride); the model groups
the J = stride actions after each frame with it (dimwam/wam.py, "Segments"), LingBot-VA's "4 actions per latent
frame" at the default stride of 4. The actions after the last frame are padded with the final action and masked
out of the action loss (`action_mask`). Action bounds for normalisation come from the training data
(`action_bounds`) and live in the model's buffers, so every checkpoint carries them.

Only successful demonstrations are used for training. Datasets must share one latent space (the same encoder
id): training on latents from different encoders would mix coordinates that mean different things.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.errors import DimwamError
from pipeline.store import LATENT, EpisodeStore


def store_path(path: str | Path) -> Path:
    """A collection dir (holding dataset.zarr) or the store itself."""
    p = Path(path)
    return p / "dataset.zarr" if (p / "dataset.zarr").exists() else p


def open_stores(paths, need_latents: bool = True) -> list[EpisodeStore]:
    stores = []
    for p in paths:
        sp = store_path(p)
        if not sp.exists():
            raise DimwamError(f"{p} does not exist; give a directory written by `dimwam collect`")
        s = EpisodeStore.open(sp)
        if s.n_episodes == 0:
            raise DimwamError(f"{sp} holds no episodes; collect some with `dimwam collect`")
        s.require_intact()  # a missing chunk is refused here, not read as zeros (a stat per chunk)
        if need_latents and (stale := s.stale(LATENT)):
            raise DimwamError(f"{sp}: the latents of repaired episodes {stale} are stale; run `dimwam encode {p}`")
        if need_latents and not s.has(LATENT):
            raise DimwamError(f"{sp} has no latents; run `dimwam encode {p}` first")
        stores.append(s)
    if need_latents:
        ids = {s.attrs.get("encoder_id") for s in stores}
        if len(ids) > 1:
            raise DimwamError(f"the datasets were encoded with different encoders {sorted(map(str, ids))}; "
                              "re-encode them with one: `dimwam encode DIR... --encoder PATH`")
    strides = {s.attrs.get("frame_stride") for s in stores}
    if len(strides) > 1:
        raise DimwamError(f"the datasets use different frame strides {sorted(strides)}; collect them alike")
    return stores


def action_bounds(episodes: list["Episode"]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension min/max of the training actions, for `WorldActionModel.set_action_stats` (the gripper
    command is ±1 by construction)."""
    a = np.concatenate([e.actions.numpy() for e in episodes])
    low, high = a.min(0), a.max(0)
    low[-1], high[-1] = -1.0, 1.0
    return low, high


@dataclass
class Episode:
    """One training episode. Letters: F frames (after the task's frame subsampling), V cameras, C latent
    channels, h×w latent grid, Ta control steps, A action dims."""

    latents: torch.Tensor  # (F, V, C, h, w) standardised latents; frame k is observed before action J·k
    actions: torch.Tensor  # (Ta, A) raw absolute joint targets + gripper, Ta = F·J (last segment padded)
    action_mask: torch.Tensor  # (Ta,) bool, False on padding after the last real action
    instruction: str
    task: str
    tmc: str
    seed: int


def load_episodes(stores: list[EpisodeStore], frame_subsample=lambda tmc: 1, successful_only: bool = True) -> list[Episode]:
    """All (successful) episodes of the stores in memory. `frame_subsample(tmc)` keeps one rendered frame in n
    (the paper's input-frame stride: 1 for M(1), 2 for M(n)); J = frame_stride · n actions per segment."""
    episodes = []
    for s in stores:
        stride = int(s.attrs["frame_stride"])
        cams = list(s.attrs["cameras"])
        lat_all = s.read(LATENT)  # (F_total, V, C, h, w)
        act_all = s.read("action")
        for i, info in enumerate(s.infos()):
            if successful_only and not info["success"]:
                continue
            n = int(frame_subsample(info["tmc"]))
            lat = lat_all[s.frame_slice(i)][::n]
            act = act_all[s.step_slice(i)]
            if lat.shape[1] != len(cams):
                raise DimwamError(f"{s.path}: latents have {lat.shape[1]} cameras, attrs say {cams}; re-run encode")
            need = lat.shape[0] * stride * n
            mask = np.arange(need) < len(act)
            act = np.concatenate([act, np.repeat(act[-1:], max(0, need - len(act)), 0)])[:need]
            episodes.append(Episode(torch.from_numpy(np.asarray(lat, np.float32)), torch.from_numpy(act.astype(np.float32)),
                                    torch.from_numpy(mask), info["instruction"], info["task"], info["tmc"], int(info["seed"])))
    if not episodes:
        raise DimwamError("no successful episodes in the datasets; collect more with `dimwam collect`")
    return episodes
