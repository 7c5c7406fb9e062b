"""Diverse Historical Event Memory (DHEM), paper Sec. III-B to III-D.

K banks of N bounded slots hold historical events (eq:memory_state). After each decision segment, the
`EventWriter` turns the segment's visual features into one candidate per bank (eq:bank_normalization,
eq:bank_conditioned_extraction) and `write_events` updates every bank by Algorithm 1 (novelty-aware
selection, eq:merge_priority .. eq:mass_merge). `MemoryReader` flattens the valid events into the token
sequence the backbone attends to (eq:slot_temporal_coordinate, eq:memory_readout); `ProgressHead`,
`progress_loss` and `diversity_loss` are the auxiliary objectives of Sec. III-E. `DHEM` at the bottom owns
the learnable parts.

Shape key: B episodes (batch), K banks, N slots per bank, D token dim, L visual tokens per segment,
R projection dim d_r, M = N*K memory tokens, C progress bins.

Design choices (where the paper is silent or we had to pick):
- Slots are 0-indexed in code: slot 0 is the anchor (paper slot 1), slot N-1 the latest event (paper
  slot N), slots 1..N-2 the middle history. N >= 4, so that one eligible adjacent middle pair exists
  (with N = 3 Algorithm 1's argmax would range over an empty set).
- Every written event has mass 1, the anchor and the initialisation copies included. The anchor's mass is
  never used (it is never merged); the latest event keeps mass 1 until it moves to the middle, where it
  can merge. Invalid slots have mass 0. Hence, per bank, the retained mass equals the writes not discarded
  plus the initialisation duplicates still present (tests/test_memory.py checks it after every write).
- "Initialisation duplicate" is a valid slot whose timestamp equals the anchor's exactly (t_r = t_1).
  When several middle slots are duplicates, the first one is evicted (they are identical copies).
- An invalid middle slot never arises from `MemoryState.empty` plus `write_events` (the first write fills
  every slot, as the paper says). The branch exists for hand-built states, e.g. an anchor + latest
  initialisation; Algorithm 1 keeps such states chronological only if their invalid middle slots form a
  suffix of the middle and no initialisation duplicate sits in the middle too.
- Ties: the earliest adjacent pair wins the argmax (eq:selected_merge_pair); equality discards
  (eq:adaptive_write_threshold uses >=). Cosines use a denominator clamped at EPS, so zero tokens give 0.
- Timestamps are floats in the candidates' dtype (merged timestamps are non-integer, eq:mass_merge);
  tau defaults to N-1.
- The readout keeps a static length M = N*K and marks invalid slots in a mask (their tokens are zeroed)
  instead of dropping them, so shapes never depend on the data. The RoPE rotation of eq:memory_readout is
  applied by the backbone's attention to queries and keys, at the coordinates returned here.
- The progress head is LayerNorm + Linear on the mean of the valid readout tokens (with bank embeddings,
  before any rotation: RoPE acts on attention scores, not on pooled content).
- A bank with no valid slot has bank mean 0 and contributes 0 to the diversity loss.

How `write_events` batches Algorithm 1: every test of the algorithm is evaluated for all B*K banks at once,
the first that passes picks the bank's return path, and each return path is a fixed slot map (a row of
`_return_paths`) into the bank's pool [slot 0, ..., slot N-1, e_new, e_pq]; one row gather builds the new
banks. The choice is made under no_grad (it is discrete); tokens reach the new state only through gathers and
the mass-weighted mean, so gradients flow to the candidates they came from. The cost is about a hundred
small tensor ops per write whatever B*K is (bench/memory.py measures it against the loop reference of
dimwam/memory_reference.py, Algorithm 1 line by line, which tests/test_memory.py checks this code against).
"""

import functools
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

EPS = 1e-8  # cosine denominator clamp: zero tokens (empty slots) have cosine 0 with everything


@dataclass(frozen=True)
class MemoryConfig:
    banks: int = 8  # K; the paper's eight banks (Sec. IV, implementation details)
    slots: int = 12  # N; the paper's 12 slots per bank; >= 4 so a middle pair can merge
    dim: int = 128  # D; must equal the backbone width the memory tokens are read into (the default's 128)
    proj_dim: int = 32  # d_r of the shared W_q, W_h; the paper gives no value, a quarter of D
    ffn_mult: int = 4  # hidden width of the writer FFN as a multiple of D, the transformer convention
    progress_bins: int = 10  # B = 10 progress bins (Sec. IV)
    tau: float | None = None  # temporal decay of eq:merge_priority; None means N - 1, as in the paper

    def __post_init__(self):
        for name in ("banks", "dim", "proj_dim", "ffn_mult", "progress_bins"):
            if getattr(self, name) < 1:
                raise ValueError(f"MemoryConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.slots < 4:
            raise ValueError(f"MemoryConfig.slots must be >= 4 (anchor, two middle slots, latest), got {self.slots}")
        if self.tau is not None and not self.tau > 0:
            raise ValueError(f"MemoryConfig.tau must be > 0 or None (meaning slots - 1), got {self.tau}")

    @property
    def decay(self) -> float:
        return float(self.slots - 1) if self.tau is None else float(self.tau)


# -----------------------------------------------------------------------------
# memory state (eq:memory_state)


@dataclass(frozen=True)
class MemoryState:
    """K banks x N slots of events e = (m, t, alpha, v), batched over B episodes (eq:memory_state).

    tokens (B, K, N, D) event tokens m; time (B, K, N) timestamps t; mass (B, K, N) accumulated masses alpha;
    valid (B, K, N) bool validity v. Immutable: `write_events` returns a new state.
    """

    tokens: torch.Tensor
    time: torch.Tensor
    mass: torch.Tensor
    valid: torch.Tensor

    def __post_init__(self):
        if self.tokens.dim() != 4:
            raise ValueError(f"tokens must be (B, K, N, D), got shape {tuple(self.tokens.shape)}")
        for name in ("time", "mass", "valid"):
            shape = tuple(getattr(self, name).shape)
            if shape != self.tokens.shape[:3]:
                raise ValueError(f"{name} must be {tuple(self.tokens.shape[:3])} like tokens, got {shape}")

    @classmethod
    def empty(cls, batch, banks, slots, dim, dtype=torch.float32, device=None) -> "MemoryState":
        """An uninitialised memory: every slot invalid, zero tokens, times and masses."""
        if slots < 4:
            raise ValueError(f"a bank needs >= 4 slots (anchor, two middle slots, latest), got {slots}")
        z = torch.zeros(batch, banks, slots, dtype=dtype, device=device)
        return cls(torch.zeros(batch, banks, slots, dim, dtype=dtype, device=device), z, z.clone(), z.bool())

    @property
    def initialized(self) -> torch.Tensor:
        """(B,) bool: every bank of the episode holds its anchor."""
        return self.valid[..., 0].all(dim=1)

    def detach(self) -> "MemoryState":
        """Cut the autograd graph here: the truncation boundary of truncated backpropagation."""
        return replace(self, tokens=self.tokens.detach())

    def to(self, device=None, dtype=None) -> "MemoryState":
        """Move to a device and/or cast tokens, times and masses to a float dtype (validity stays bool)."""
        f = lambda x: x.to(device=device, dtype=dtype)  # noqa: E731
        return MemoryState(f(self.tokens), f(self.time), f(self.mass), self.valid.to(device=device))

    def nbytes(self) -> int:
        return sum(x.numel() * x.element_size() for x in (self.tokens, self.time, self.mass, self.valid))


# -----------------------------------------------------------------------------
# maintenance: Algorithm 1, applied to all B*K banks at once


class Branch(IntEnum):
    """Algorithm 1's return paths, in the order its conditions are tested (write_events relies on it)."""

    INIT = 0  # uninitialised bank: fill all slots with e_new, slot 0 is the anchor
    REPLACE_LATEST = 1  # the latest slot is an initialisation duplicate (t_N = t_1): e_N <- e_new
    EVICT_DUPLICATE = 2  # a middle initialisation duplicate: remove it, compact, e_N to N-1, e_new at N
    FILL_INVALID = 3  # an invalid middle slot: e_N moves there, e_new at N
    DISCARD = 4  # rho_new >= rho(p*, q*): the bank stays unchanged
    MERGE = 5  # fuse (p*, q*), compact, e_N to N-1, e_new at N


@functools.lru_cache(maxsize=None)
def _return_paths(N: int, device: torch.device) -> torch.Tensor:
    """Algorithm 1's return paths as slot maps into a bank's pool [slot 0, ..., slot N-1, e_new, e_pq].

    Returns (len(Branch), N-2, N) long: row [b, j] says where each slot of the updated bank comes from on
    branch b with slot parameter j, the position in the middle of the duplicate r, the hole f or the pair p*
    (r = f = p* = j + 1); branches without a parameter repeat their one row.
    """
    keep, NEW, MERGED = list(range(N)), N, N + 1
    rows = {
        Branch.INIT: lambda j: [NEW] * N,
        Branch.REPLACE_LATEST: lambda j: keep[:-1] + [NEW],
        Branch.EVICT_DUPLICATE: lambda r: keep[:r] + keep[r + 1:] + [NEW],  # e_N lands in N-2
        Branch.FILL_INVALID: lambda f: keep[:f] + [N - 1] + keep[f + 1:-1] + [NEW],
        Branch.DISCARD: lambda j: keep,
        Branch.MERGE: lambda p: keep[:p] + [MERGED] + keep[p + 2:] + [NEW],  # e_N lands in N-2 (p* <= N-3)
    }
    return torch.tensor([[rows[b](j + 1) for j in range(N - 2)] for b in Branch], device=device)


@functools.lru_cache(maxsize=64)
def _pool_rows(B: int, K: int, P: int, device: torch.device) -> torch.Tensor:
    return torch.arange(0, B * K * P, P, device=device).view(B, K, 1)  # (B, K, 1) first row of each pool


def _priority(cos, dt, tau):
    return (1 + cos) * 0.5 * torch.exp(dt.abs() * (-1 / tau))  # eq:merge_priority


def merge_priority(m_p, m_q, t_p, t_q, tau):
    """rho(p, q) = (1 + cos(m_p, m_q)) / 2 * exp(-|t_p - t_q| / tau) over leading dims (eq:merge_priority).

    m_p, m_q (..., D); t_p, t_q (...). Also the novelty test of eq:new_event_redundancy.
    """
    cos = torch.linalg.vecdot(m_p, m_q) / (m_p.norm(dim=-1) * m_q.norm(dim=-1)).clamp_min(EPS)
    return _priority(cos, t_p - t_q, tau)


def _first_true(x):
    """Index of the first True along the last dim (0 when none): max returns the first maximal index."""
    return x.max(dim=-1).indices


def write_events(state: MemoryState, candidates, t, tau=None, *, return_branch=False, return_src=False):
    """Update every bank with its candidate event e_new = (u, t, 1, 1) by Algorithm 1. Pure: no parameters.

    state: MemoryState (B, K, N, D); candidates (B, K, D), the bank-conditioned features u~; t the segment
    index, an int/float or a (B,) tensor; tau the decay of eq:merge_priority (default N - 1).
    Returns the new MemoryState in the candidates' dtype, and with return_branch also a (B, K) long tensor of
    `Branch` codes, with return_src also the (B, K, N) long slot map: new slot n holds pool entry src[..., n] of
    [old slot 0, ..., old slot N-1, e_new, e_pq] (callers track where each event came from with it).
    All tests are evaluated for every bank at once and each bank's return path is one row of `_return_paths`,
    so there is no Python loop over banks or slots; gradients reach the candidates through row gathers and the
    weighted mean of eq:mass_merge.
    """
    B, K, N, D = state.tokens.shape
    if candidates.shape != (B, K, D):
        raise ValueError(f"candidates must be {(B, K, D)}, got {tuple(candidates.shape)}")
    tau = float(N - 1) if tau is None else float(tau)
    dtype, device = candidates.dtype, candidates.device
    if state.tokens.dtype != dtype or state.tokens.device != device:
        state = state.to(device=device, dtype=dtype)
    if isinstance(t, (int, float)):
        t_new = torch.full((B, K, 1), float(t), dtype=dtype, device=device)  # (B, K, 1)
    else:
        t_new = torch.as_tensor(t).to(dtype=dtype, device=device).expand(B).view(B, 1, 1).expand(B, K, 1)
    # each bank's pool [slot 0, ..., slot N-1, e_new, e_pq]; e_pq, the merge of (p*, q*), is filled in below
    u = candidates[:, :, None]  # (B, K, 1, D)
    tok = torch.cat([state.tokens, u, u], dim=2)  # (B, K, N+2, D)
    time = torch.cat([state.time, t_new, t_new], dim=2)  # (B, K, N+2)
    mass = torch.cat([state.mass, torch.ones_like(t_new).expand(B, K, 2)], dim=2)  # (B, K, N+2)
    valid = torch.cat([state.valid, torch.ones_like(state.valid[..., :2])], dim=2)  # (B, K, N+2)

    with torch.no_grad():  # choosing the return path is discrete: no gradient flows through priorities
        # priorities of adjacent pool slots (s, s+1), s = 1..N-1: the middle pairs s <= N-3, then
        # (middle end, latest), never eligible, then (latest, e_new)
        norm = tok.norm(dim=-1)[..., 1:N + 1]  # (B, K, N); on the contiguous pool, half the time of a slice's
        x, ts = tok[:, :, 1:N + 1], time[..., 1:N + 1]  # (B, K, N, D), (B, K, N)
        cos = torch.linalg.vecdot(x[:, :, :-1], x[:, :, 1:]) / (norm[..., :-1] * norm[..., 1:]).clamp_min(EPS)
        rho = _priority(cos, ts[..., 1:] - ts[..., :-1], tau)  # (B, K, N-1) eq:merge_priority
        rho_new = rho[..., -1]  # (B, K) eq:new_event_redundancy
        eligible = valid[..., 1:N - 2] & valid[..., 2:N - 1]  # (B, K, N-3) eq:eligible_adjacent_pairs
        rho = rho[..., :N - 3].masked_fill(~eligible, float("-inf"))  # (B, K, N-3)
        pair = rho.argmax(dim=-1, keepdim=True)  # (B, K, 1) eq:selected_merge_pair, p* = pair + 1; earliest on ties
        rho_star = rho.gather(-1, pair)[..., 0]  # (B, K)

        duplicate = valid[..., :N] & (time[..., :N] == time[..., :1])  # (B, K, N) initialisation duplicates
        middle_dup, middle_hole = duplicate[..., 1:-1], ~valid[..., 1:N - 1]  # (B, K, N-2)
        tests = torch.stack([  # (B, K, 6) the tests of Algorithm 1, in its order (= the Branch order)
            ~valid[..., 0],  # uninitialised
            duplicate[..., -1],  # t_N = t_1
            middle_dup.any(-1),
            middle_hole.any(-1),
            rho_new >= rho_star,  # eq:adaptive_write_threshold
            torch.ones_like(rho_new, dtype=torch.bool),  # otherwise: merge
        ], dim=-1)
        branch = _first_true(tests)  # (B, K) the first return path whose test passes
        dup, hole, pair = _first_true(middle_dup), _first_true(middle_hole), pair[..., 0]  # (B, K) each
        param = torch.stack([pair, pair, dup, hole, pair, pair], dim=-1).gather(-1, branch[..., None])  # Branch order
        src = _return_paths(N, device)[branch, param[..., 0]]  # (B, K, N) slot map of each bank's return path

    # eq:mass_merge of (p*, q*), computed for every bank, used by the merging ones; in place into the pool,
    # whose old values no backward needs
    pq = torch.stack([pair + 1, pair + 2], dim=-1)  # (B, K, 2) slots p*, q*
    bank = _pool_rows(B, K, N + 2, device)  # (B, K, 1) first row of each bank's pool in tok.view(-1, D)
    m = tok.view(-1, D).index_select(0, (bank + pq).flatten()).view(B, K, 2, D)  # (B, K, 2, D) m_p, m_q
    a = mass.gather(-1, pq)  # (B, K, 2) alpha_p, alpha_q; masses carry no gradient
    mass[..., N + 1] = a.sum(-1)  # alpha_pq
    w = a / mass[..., N + 1:].clamp_min(EPS)  # (B, K, 2) clamp: banks with holes are computed, never used
    tok[:, :, N + 1] = (w[..., None] * m).sum(2)  # m_pq
    time[..., N + 1] = (w * time.gather(-1, pq)).sum(-1)  # t_pq, between t_p and t_q: stays chronological

    new = MemoryState(tok.view(-1, D).index_select(0, (bank + src).flatten()).view(B, K, N, D),  # (B, K, N, D)
                      time.gather(-1, src), mass.gather(-1, src), valid.gather(-1, src))
    out = (new,) + ((branch,) if return_branch else ()) + ((src,) if return_src else ())
    return out if len(out) > 1 else new


# -----------------------------------------------------------------------------
# writing (eq:bank_normalization, eq:bank_conditioned_extraction)


class EventWriter(nn.Module):
    """Per-bank candidate events from one segment's visual features, by learnable bank queries."""

    def __init__(self, cfg: MemoryConfig):
        super().__init__()
        D, R = cfg.dim, cfg.proj_dim
        self.queries = nn.Parameter(torch.randn(cfg.banks, D))  # q_k; unit scale, LN_q normalises anyway
        self.ln_x, self.ln_q, self.ln_o = nn.LayerNorm(D), nn.LayerNorm(D), nn.LayerNorm(D)
        self.w_q = nn.Linear(D, R, bias=False)  # shared across banks
        self.w_h = nn.Linear(D, R, bias=False)
        self.ffn = nn.Sequential(nn.Linear(D, cfg.ffn_mult * D), nn.GELU(), nn.Linear(cfg.ffn_mult * D, D))

    def attention(self, features, mask=None):
        """features (B, L, D), mask (B, L) bool (True = real token) or None -> (normalised features h (B, L, D),
        each bank's token weights a_{i,k,j} (B, K, L)); eq:bank_normalization, eq:bank_conditioned_extraction."""
        h = self.ln_x(features)  # (B, L, D) eq:bank_normalization
        r = self.ln_q(self.queries)  # (K, D) eq:bank_normalization
        q, k = self.w_q(r), self.w_h(h)  # (K, R), (B, L, R)
        logits = torch.einsum("kr,blr->bkl", q, k) / q.shape[-1] ** 0.5  # (B, K, L) eq:bank_conditioned_extraction
        if mask is not None:
            logits = logits.masked_fill(~mask[:, None, :], torch.finfo(logits.dtype).min)
        return h, logits.softmax(dim=-1)

    def forward(self, features, mask=None):
        """features (B, L, D), mask (B, L) bool (True = real token) or None -> candidates (B, K, D)."""
        h, a = self.attention(features, mask)  # (B, L, D), (B, K, L)
        s = torch.einsum("bkl,bld->bkd", a, h)  # (B, K, D) attended summary s_{i,k}
        return s + self.ffn(self.ln_o(s))  # (B, K, D) candidate u~_{i,k}, eq:bank_conditioned_extraction


# -----------------------------------------------------------------------------
# reading (eq:slot_temporal_coordinate, eq:memory_readout)


class MemoryReadout(NamedTuple):
    """What the backbone attends to: tokens (B, M, D), positions (B, M) float RoPE coordinates, mask (B, M)."""

    tokens: torch.Tensor
    positions: torch.Tensor
    mask: torch.Tensor


class MemoryReader(nn.Module):
    """Flattens valid events slot-major / bank-minor with a bank identity embedding (eq:memory_readout).

    Contract with the backbone: memory token j = n*K + k holds m_{k,n} + b_k; rotate its query/key by RoPE at
    positions[:, j], the same 1-D coordinate units as the current segment's pi_cur; attend to it only where
    mask[:, j] (invalid slots are zeroed too); never append these tokens to the KV cache.
    """

    def __init__(self, cfg: MemoryConfig):
        super().__init__()
        self.bank_embedding = nn.Parameter(torch.randn(cfg.banks, cfg.dim) * 0.02)  # b_k, GPT-style init

    def forward(self, state: MemoryState, pi_cur) -> MemoryReadout:
        """state (B, K, N, D), pi_cur float or (B,) -> MemoryReadout of M = N*K tokens."""
        B, K, N, D = state.tokens.shape
        x = state.tokens + self.bank_embedding[:, None, :].to(state.tokens.dtype)  # (B, K, N, D) m + b_k
        x = x.transpose(1, 2).reshape(B, N * K, D)  # (B, M, D) slot-major, bank-minor
        mask = state.valid.transpose(1, 2).reshape(B, N * K)  # (B, M)
        x = x * mask[..., None]
        pi_cur = torch.as_tensor(pi_cur, dtype=x.dtype, device=x.device).expand(B)  # (B,)
        n = torch.arange(N, dtype=x.dtype, device=x.device)  # (N,)
        pi = pi_cur[:, None] - 2 * (N - 1 - n)  # (B, N) eq:slot_temporal_coordinate, shared by all banks
        return MemoryReadout(x, pi.repeat_interleave(K, dim=1), mask)  # positions (B, M)


# -----------------------------------------------------------------------------
# auxiliary objectives (eq:progress_prediction .. eq:diversity_loss)


class ProgressHead(nn.Module):
    """h_prog on mean-pooled valid memory tokens -> progress-bin logits (eq:progress_prediction)."""

    def __init__(self, cfg: MemoryConfig):
        super().__init__()
        self.ln = nn.LayerNorm(cfg.dim)
        self.proj = nn.Linear(cfg.dim, cfg.progress_bins)

    def forward(self, tokens, mask):
        """tokens (B, M, D), mask (B, M) bool -> logits (B, C); softmax gives p_i."""
        w = mask.to(tokens.dtype)[..., None]  # (B, M, 1)
        pooled = (tokens * w).sum(1) / w.sum(1).clamp_min(1)  # (B, D) Pool over valid tokens
        return self.proj(self.ln(pooled))


def progress_targets(i, T, bins):
    """Target bins y_i = min(floor(bins * r_i), bins - 1) with r_i = i / (T - 1), or 0 when T = 1.

    i, T: ints or long tensors of one shape (zero-indexed segment, segments in the demonstration).
    Integer arithmetic, so bin edges are exact. eq:progress_ratio, eq:progress_loss.
    """
    i, T = torch.as_tensor(i, dtype=torch.long), torch.as_tensor(T, dtype=torch.long)
    y = torch.where(T > 1, (bins * i) // (T - 1).clamp_min(1), 0)  # floor(B r_i); r_i = 0 for T = 1
    return y.clamp(max=bins - 1)


def progress_loss(logits, targets):
    """-log p_{i, y_i} averaged over the batch (eq:progress_loss). logits (B, C), targets (B,) long."""
    return F.cross_entropy(logits, targets.to(logits.device))


def diversity_loss(state: MemoryState):
    """Mean over bank pairs k < l of the squared cosine of normalised bank means, averaged over B.

    eq:bank_mean, eq:diversity_loss. Scalar; 0 for K = 1.
    """
    B, K, N, D = state.tokens.shape
    if K < 2:
        return state.tokens.new_zeros(())
    w = state.valid.to(state.tokens.dtype)[..., None]  # (B, K, N, 1)
    mu = (state.tokens * w).sum(2) / w.sum(2).clamp_min(1)  # (B, K, D) eq:bank_mean
    mu = mu / mu.norm(dim=-1, keepdim=True).clamp_min(EPS)  # (B, K, D) normalised bank mean
    gram = mu @ mu.transpose(1, 2)  # (B, K, K)
    k, l = torch.triu_indices(K, K, offset=1, device=gram.device)  # the |P| = K(K-1)/2 pairs
    return (gram[:, k, l] ** 2).mean()  # eq:diversity_loss


# -----------------------------------------------------------------------------
# the top module


class DHEM(nn.Module):
    """Owns the learnable parts of the memory; the state itself travels outside (it is not a buffer)."""

    def __init__(self, cfg: MemoryConfig):
        super().__init__()
        self.cfg = cfg
        self.writer = EventWriter(cfg)
        self.reader = MemoryReader(cfg)
        self.progress_head = ProgressHead(cfg)

    def init_state(self, batch) -> MemoryState:
        p = self.reader.bank_embedding
        return MemoryState.empty(batch, self.cfg.banks, self.cfg.slots, self.cfg.dim, dtype=p.dtype, device=p.device)

    def write(self, state, features, t, mask=None) -> MemoryState:
        """Write one segment's real-observation features (B, L, D) at segment index t (Algorithm 1)."""
        return write_events(state, self.writer(features, mask), t, tau=self.cfg.decay)

    def read(self, state, pi_cur) -> MemoryReadout:
        return self.reader(state, pi_cur)

    def progress(self, readout: MemoryReadout):
        """Progress-bin logits (B, C) from a readout; training only."""
        return self.progress_head(readout.tokens, readout.mask)
