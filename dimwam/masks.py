"""Who sees whom in the video-action transformer: attention masks from per-token metadata, and the token
bundle they read (the dense version of LingBot-VA's FlexAttnFunc._get_mask_mod; see dimwam/backbone.py).

Video chunk k is block 2k and action chunk k is block 2k+1; clean tokens see clean blocks with id <= theirs;
noisy tokens see clean blocks with id < theirs and the noisy tokens of their own block; nothing outside the local
window of W segments (`block_mask`). `hide_history` removes executed-action keys (action-history dropout),
`memory_mask` lets only the noisy tokens of a segment see the memory read for it, and `partition` re-splits the
dense mask into the only key sets it allows, for training at a fraction of the cost (tests/test_backbone.py
checks the two agree).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import torch


def block_mask(q_segment, q_action, q_noisy, k_segment, k_action, k_noisy, window: int):
    """Which keys each query may attend to, from token metadata. All inputs (L,) -> (Lq, Lk) bool.

    segment: long segment index; action: bool, True for action tokens (block 2k+1), False for video (block 2k);
    noisy: bool, True for tokens being denoised. Rules (docs/design.md, "Model"):
    clean -> clean blocks with id <= own;
    noisy -> clean blocks with id < own; noisy -> noisy tokens of the own block only; clean never sees noisy;
    and only keys of the last `window` segments, the query's own included.
    """
    qb = (2 * q_segment + q_action.long())[:, None]  # (Lq, 1) block ids
    kb = (2 * k_segment + k_action.long())[None, :]  # (1, Lk)
    qn, kn = q_noisy[:, None], k_noisy[None, :]
    clean_to_clean = ~qn & ~kn & (kb <= qb)
    noisy_to_clean = qn & ~kn & (kb < qb)
    noisy_to_noisy = qn & kn & (kb == qb)
    in_window = (q_segment[:, None] - k_segment[None, :]) < window  # k_segment <= q_segment follows from the rules
    return (clean_to_clean | noisy_to_clean | noisy_to_noisy) & in_window


def hide_history(q_segment, q_action, q_noisy, k_segment, k_action, k_noisy, keep: int = 1):
    """What action-history dropout takes out of `block_mask`: (Lq, Lk) True where the key is a clean action token
    (an executed action), except the `keep` latest executed actions before a segment (the last `keep` clean action
    tokens of segment q - 1), which the noisy tokens of segment q keep. keep = 1: the arm's commanded position,
    without the motion that came before it; keep = J (actions_per_segment): the whole latest executed chunk, i.e.
    the latest motion too. The kept tokens see no other action but each other (and, as `block_mask` says, clean
    video), so no older history reaches them either. Inputs (L,) as in `block_mask`; a segment's clean action
    tokens must be contiguous in the keys, in order (true of the training sequence and of the streaming cache)."""
    ca = k_action & ~k_noisy
    # a clean action token is among the last `keep` of its segment iff the key `keep` places on is not a clean
    # action of the same segment (the run is contiguous)
    ahead_ca = torch.cat([ca[keep:], ca.new_zeros(min(keep, ca.shape[0]))])
    ahead_seg = torch.cat([k_segment[keep:], k_segment.new_full((min(keep, ca.shape[0]),), -1)])
    latest = ca & ~(ahead_ca & (ahead_seg == k_segment))
    same = k_segment[None, :] == q_segment[:, None]
    keep_qk = latest[None, :] & ((q_noisy[:, None] & (k_segment[None, :] == q_segment[:, None] - 1))
                                 | ((q_action & ~q_noisy)[:, None] & same))
    return ca[None, :] & ~keep_qk


def memory_mask(q_segment, q_noisy, m_segment, m_valid):
    """Memory visibility: a noisy query sees the valid memory tokens read for its own segment, a clean one none.

    q_segment (Lq,) long, q_noisy (Lq,) bool, m_segment (M,) long (the segment each readout belongs to),
    m_valid (B, M) bool -> (B, Lq, M) bool.
    """
    own = q_noisy[:, None] & (q_segment[:, None] == m_segment[None, :])  # (Lq, M)
    return own[None] & m_valid[:, None, :]


class Layout(NamedTuple):
    """An exact re-partition of a dense training mask into two small attention problems (the CPU fast path).

    By the rules of `block_mask`/`memory_mask`, clean queries only see clean keys, and the noisy queries of segment s
    only see clean keys, the noisy tokens of segment s and the memory read for segment s. So attention runs as
    clean (Lc queries x Lc keys) plus, per segment, noisy (n queries x Lc + n + M keys): the same result as the dense
    mask at a fraction of its Lq x Lk cost. clean (Lc,) and noisy (S, n) index the token sequence;
    mask_clean (B|1, Lc, Lc); mask_noisy (B|1, S, n, Lc + n + M) over keys [clean | own noisy | own memory].
    """

    clean: torch.Tensor
    noisy: torch.Tensor
    mask_clean: torch.Tensor
    mask_noisy: torch.Tensor


def partition(tokens: "Tokens", mask, mem_mask=None, segments: int | None = None) -> Layout:
    """Layout from a dense mask (B|1, L, L) and memory mask (B, L, S M) or None; noisy tokens must be the same
    number per segment (true of a training window). Raises if the dense mask sees across the partition."""
    L = tokens.x.shape[1]
    ar = torch.arange(L, device=mask.device)
    clean = ar[~tokens.noisy]
    idx = ar[tokens.noisy]
    idx = idx[torch.argsort(tokens.segment[idx], stable=True)]
    S = int(tokens.segment.max()) + 1 if segments is None else segments
    noisy = idx.reshape(S, -1)  # (S, n) noisy tokens grouped by segment
    n = noisy.shape[1]
    rows = mask[:, noisy.flatten()]  # (B|1, S n, L)
    own = rows[:, :, noisy.flatten()].unflatten(1, (S, n)).unflatten(3, (S, n))  # (B|1, S, n, S, n)
    own_diag = torch.diagonal(own, dim1=1, dim2=3).permute(0, 3, 1, 2)  # (B|1, S, n, n)
    if own.sum() != own_diag.sum() or mask[:, clean][:, :, idx].any():
        raise ValueError("the mask is not partitionable: noisy tokens see another segment's noisy tokens, or clean see noisy")
    parts = [rows[:, :, clean].unflatten(1, (S, n)), own_diag]  # (B|1, S, n, Lc), (B|1, S, n, n)
    if mem_mask is not None:
        if mem_mask[:, clean].any():
            raise ValueError("clean tokens must not see memory")
        mm = mem_mask[:, noisy.flatten()].unflatten(1, (S, n)).unflatten(3, (S, -1))  # (B, S, n, S, M)
        mm_diag = torch.diagonal(mm, dim1=1, dim2=3).permute(0, 3, 1, 2)  # (B, S, n, M)
        if mm.sum() != mm_diag.sum():
            raise ValueError("noisy tokens must see only the memory of their own segment")
        parts = [p.expand(mm_diag.shape[0], -1, -1, -1) for p in parts] + [mm_diag]
    return Layout(clean, noisy, mask[:, clean][:, :, clean], torch.cat(parts, dim=-1))


# -----------------------------------------------------------------------------
# tokens and their metadata


class Tokens(NamedTuple):
    """Embedded tokens with everything attention needs to place them.

    x (B, L, D); temb (B, L, D) timestep embedding (final adaLN); mod (B, L, 6, D) per-block adaLN modulation;
    pos (B, L, 3) RoPE coordinates (frame, row, column); segment (L,) long; action (L,) bool; noisy (L,) bool.
    """

    x: torch.Tensor
    temb: torch.Tensor
    mod: torch.Tensor
    pos: torch.Tensor
    segment: torch.Tensor
    action: torch.Tensor
    noisy: torch.Tensor


def cat_tokens(parts: Sequence[Tokens]) -> Tokens:
    """Concatenate along the token axis."""
    return Tokens(*(torch.cat([getattr(p, f) for p in parts], dim=1 if f in ("x", "temb", "mod", "pos") else 0)
                    for f in Tokens._fields))
