"""Training data from one or more zarr stores: episodes as segments of (latent frame, 4 actions).

Segment k of an episode is the clean latent frame k (rendered at step k·stride, the observation before action
k·stride) and the `stride` actions k·stride .. k·stride+stride-1 that follow it, which is LingBot-VA's "4 actions
per latent frame" at the default stride of 4. The last segment's missing actions are padded with the final action
and masked out of the action loss (`action_mask`). Actions are normalised per dimension to [-1, 1] with the
min/max of the training data (`ActionNorm`), stored in every checkpoint so replay undoes it exactly.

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

# Batch keys (one per tensor of an `Episode`, so stages and the model agree on names)
LATENTS, ACTIONS, ACTION_MASK, INSTRUCTION = "latents", "actions", "action_mask", "instruction"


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


@dataclass
class ActionNorm:
    """Per-dimension affine map of actions to [-1, 1]; the gripper (already ±1) passes through unchanged."""

    low: np.ndarray  # (A,)
    high: np.ndarray  # (A,)

    @classmethod
    def fit(cls, actions: np.ndarray) -> "ActionNorm":
        low, high = actions.min(0).astype(np.float64), actions.max(0).astype(np.float64)
        low[-1], high[-1] = -1.0, 1.0  # gripper command is binary ±1
        pad = np.maximum(1e-3, 0.05 * (high - low))  # headroom: rollouts may leave the demonstrated range a little
        pad[-1] = 0.0
        return cls(low - pad, high + pad)

    def normalize(self, a):
        return 2 * (a - self.low) / (self.high - self.low) - 1

    def denormalize(self, a):
        return (np.asarray(a) + 1) / 2 * (self.high - self.low) + self.low

    def to_dict(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "ActionNorm":
        return cls(np.asarray(d["low"]), np.asarray(d["high"]))


@dataclass
class Episode:
    """One training episode, segment-major. Letters: S segments, V cameras, C latent channels, h×w latent grid,
    P actions per segment (= frame stride), A action dims."""

    latents: torch.Tensor  # (S, V, C, h, w)
    actions: torch.Tensor  # (S, P, A) normalised
    action_mask: torch.Tensor  # (S, P) bool, False on padding after the last real action
    instruction: str
    task: str
    seed: int


def load_episodes(stores: list[EpisodeStore], norm: ActionNorm | None = None,
                  successful_only: bool = True) -> tuple[list[Episode], ActionNorm]:
    """All (successful) episodes of the stores in memory, with actions normalised by `norm` (fitted if None)."""
    raw = []
    for s in stores:
        stride = int(s.attrs["frame_stride"])
        cams = list(s.attrs["cameras"])
        lat_all = s.read(LATENT)  # (F_total, V, C, h, w)
        act_all = s.read("action")
        for i, info in enumerate(s.infos()):
            if successful_only and not info["success"]:
                continue
            fs, ss = s.frame_slice(i), s.step_slice(i)
            lat, act = lat_all[fs], act_all[ss]
            if lat.shape[1] != len(cams):
                raise DimwamError(f"{s.path}: latents have {lat.shape[1]} cameras, attrs say {cams}; re-run encode")
            raw.append((lat, act, stride, info))
    if not raw:
        raise DimwamError("no successful episodes in the datasets; collect more with `dimwam collect`")
    if norm is None:
        norm = ActionNorm.fit(np.concatenate([a for _, a, _, _ in raw]))
    episodes = []
    for lat, act, stride, info in raw:
        n_seg = lat.shape[0]
        need = n_seg * stride
        mask = np.arange(need) < len(act)
        act = np.concatenate([act, np.repeat(act[-1:], max(0, need - len(act)), 0)])[:need]
        a = norm.normalize(act).reshape(n_seg, stride, -1)  # (S, P, A)
        episodes.append(Episode(torch.from_numpy(np.asarray(lat, np.float32)), torch.from_numpy(a.astype(np.float32)),
                                torch.from_numpy(mask.reshape(n_seg, stride)), info["instruction"], info["task"],
                                int(info["seed"])))
    return episodes, norm
