"""The shared video-action transformer: a small LingBot-VA (docs/design.md, "Model";
Robbyant/lingbot-va, wan_va/modules/model.py).

One stack of transformer blocks processes video-latent patch tokens and action tokens together. Each modality
has its own input embedder, its own timestep embedder (adaLN conditioning) and its own output head; the blocks
are shared. A block is adaLN-modulated self-attention (RMS-normalised queries/keys, 3-axis RoPE), cross-attention
to the instruction tokens, and an adaLN-modulated MLP, as in LingBot-VA's WanTransformerBlock.

Who sees whom is decided by `block_mask` from per-token metadata (segment, modality, noisy or clean), the dense
version of LingBot-VA's FlexAttnFunc._get_mask_mod: video chunk k is block 2k and action chunk k is block 2k+1;
clean tokens see clean blocks with id <= theirs; noisy tokens see clean blocks with id < theirs and the noisy
tokens of their own block; nothing outside the local window of W segments. Memory tokens (DHEM readouts) enter
attention as extra keys/values only: each block projects them with its own key/value weights, they are visible
only to the noisy tokens of the segment they were read for (`memory_mask`), and they are never returned as
cacheable keys/values. In training, `partition` re-splits the dense mask into the only key sets it allows (clean
queries: clean keys; noisy queries of segment s: clean keys, segment s's noisy tokens and memory), which gives the
same attention at a fraction of the cost; tests check the two agree.

Shape key: B batch, S segments, V cameras, C latent channels, h x w one camera's latent, p patch, Lv video tokens
per frame = V (h/p)(w/p), J actions per segment, Jh = J x action_horizon noisy actions per segment, A action dim,
L tokens, D width, H heads, E head dim, T instruction tokens, M memory tokens, X keys (prefix + L + M).

Design choices (where LingBot-VA or the paper leave it open, or the CPU forces it):
- Cameras sit side by side along the latent width before patchifying, as LingBot-VA concatenates its camera
  latents; RoPE coordinates are (frame, row, column) with column running across cameras.
- Action j of segment k is placed at frame coordinate (k - 1) + (j + 1)/(J + 1), row = column = -1: between
  the frame it starts from and the frame it leads to (wam.py: segment k's actions lead from frame k-1 to k).
  LingBot-VA uses the same fractional offsets and -1 spatial ids. With an action horizon H > 1, action
  j = m J + r (r < J) of a noisy chunk is at the coordinate it would have in segment k + m: (k + m - 1) +
  (r + 1)/(J + 1), continuing past the frame.
- Memory tokens get row = column = -1 and their frame coordinate from MemoryReader (eq:slot_temporal_coordinate).
- Instruction conditioning: no pretrained text encoder can be downloaded here, so words are hashed (crc32) into
  a small learned vocabulary, embedded with learned positions and a 2-layer MLP; blocks cross-attend to them.
- adaLN-Zero initialisation (DiT): modulation projections, gate tables and output heads start at zero, so every
  block starts as the identity and the model predicts v = 0. LingBot-VA starts from Wan2.2 weights instead.
- Keys/values of memory tokens go through a per-block LayerNorm, then the block's own key/value projections;
  they are not updated across layers (they are not queries).
"""

import math
import re
import zlib
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from dimwam import observation
from dimwam.masks import Layout, Tokens


@dataclass(frozen=True)
class BackboneConfig:
    d_model: int = 128  # D; small enough for 2 CPU cores (docs/design.md, "Scale")
    layers: int = 4  # transformer blocks
    heads: int = 4  # attention heads; head dim D/H = 32 splits into RoPE axes 12/10/10
    ffn_mult: int = 4  # MLP hidden width as a multiple of D, the transformer convention
    latent_channels: int = 8  # C of the frozen image autoencoder (encoder.py)
    latent_size: int = 8  # h = w of one camera's latent: 64 px / 8
    cameras: int = len(observation.CAMERAS)  # V; in a preset, len(data.cameras) (dimwam.config.Preset)
    patch: int = 4  # p: 4x4 latent patches, 4 tokens per camera at 64 px; LingBot-VA's 2x2 costs 2x per segment here
    action_dim: int = 8  # A: 7 absolute joint positions + gripper (docs/design.md, "Tasks")
    actions_per_segment: int = 4  # J: 4 actions per latent frame, as LingBot-VA
    # H: segments of actions each segment's noisy action tokens carry (J H of them: the J leading to its frame,
    # then the next J (H - 1)); 1 = LingBot-VA's recipe, > 1 a longer chunk (not LingBot-VA's; dimwam/wam.py)
    action_horizon: int = 1
    # G: noisy actions per noisy action token (the predicted chunk's J H actions as J H / G tokens; G must divide
    # J); 1 = one token per action, as LingBot-VA. The clean (executed) action tokens stay one per action, so the
    # action history and its dropout are unchanged. Not in LingBot-VA: G > 1 cuts the tokens of a long chunk
    # (H = 4: 16 noisy action tokens per segment -> 4 at G = 4; docs/design.md, "Action horizon")
    actions_per_token: int = 1
    window: int = observation.WINDOW  # W: segments of local context a token can see, its own included (paper: 30)
    text_vocab: int = 1024  # hashed word vocabulary of the instruction embedding
    text_len: int = 32  # instruction tokens kept (BOS + words), longer instructions are truncated
    freq_dim: int = 64  # sinusoidal features of the timestep before its MLP
    rope_theta: float = 10000.0  # RoPE base, as Wan/LingBot-VA

    def __post_init__(self):
        for name in ("d_model", "layers", "heads", "ffn_mult", "latent_channels", "latent_size", "cameras",
                     "patch", "action_dim", "actions_per_segment", "action_horizon", "actions_per_token", "window",
                     "text_len", "freq_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"BackboneConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.heads:
            raise ValueError(f"BackboneConfig.d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        if self.head_dim % 2 or self.head_dim < 8:
            raise ValueError(f"head dim d_model/heads must be even and >= 8 for 3-axis RoPE, got {self.head_dim}")
        if self.latent_size % self.patch:
            raise ValueError(f"BackboneConfig.latent_size ({self.latent_size}) must be divisible by patch ({self.patch})")
        if self.actions_per_segment % self.actions_per_token:
            raise ValueError(f"BackboneConfig.actions_per_token ({self.actions_per_token}) must divide "
                             f"actions_per_segment ({self.actions_per_segment}): a token packs actions of one segment")
        if self.text_vocab < 3:
            raise ValueError(f"BackboneConfig.text_vocab must be >= 3 (pad, BOS, words), got {self.text_vocab}")
        if self.freq_dim % 2:
            raise ValueError(f"BackboneConfig.freq_dim must be even, got {self.freq_dim}")

    @property
    def head_dim(self) -> int:
        return self.d_model // self.heads

    @property
    def chunk_actions(self) -> int:
        """Jh = J x action_horizon: noisy action tokens per segment (the predicted chunk); the clean (executed) ones stay J."""
        return self.actions_per_segment * self.action_horizon

    @property
    def noisy_action_tokens(self) -> int:
        """Jh / G: noisy action tokens per segment."""
        return self.chunk_actions // self.actions_per_token

    @property
    def tokens_per_frame(self) -> int:
        """Lv: patch tokens of one latent frame, all cameras."""
        return self.cameras * (self.latent_size // self.patch) ** 2


# -----------------------------------------------------------------------------
# instruction tokens


def tokenize_instruction(texts, vocab: int, max_len: int):
    """Hash words into ids: 0 pad, 1 BOS, 2.. words (crc32 mod vocab-2). Deterministic across processes.

    texts: a string or a list of B strings -> ids (B, T) long, mask (B, T) bool with T = max_len.
    """
    texts = [texts] if isinstance(texts, str) else list(texts)
    ids = torch.zeros(len(texts), max_len, dtype=torch.long)
    for b, text in enumerate(texts):
        words = re.findall(r"[a-z0-9]+", text.lower())
        row = [1] + [2 + zlib.crc32(w.encode()) % (vocab - 2) for w in words]
        row = row[:max_len]
        ids[b, : len(row)] = torch.tensor(row)
    return ids, ids > 0


class TextEncoder(nn.Module):
    """Hashed-word embedding + learned positions + MLP: the stand-in for LingBot-VA's T5 text features."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        D = cfg.d_model
        self.embed = nn.Embedding(cfg.text_vocab, D)
        self.pos = nn.Parameter(torch.randn(cfg.text_len, D) * 0.02)
        self.mlp = nn.Sequential(nn.Linear(D, D), nn.GELU(approximate="tanh"), nn.Linear(D, D))

    def forward(self, ids):
        """ids (B, T) long -> (B, T, D)."""
        return self.mlp(self.embed(ids) + self.pos[: ids.shape[1]])


# -----------------------------------------------------------------------------
# timestep conditioning (adaLN) and rotary positions


def timestep_features(t, dim: int):
    """Sinusoidal features, cosine first (Wan's flip_sin_to_cos). t (...) float -> (..., dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[..., None] * freqs  # (..., dim/2)
    return torch.cat([args.cos(), args.sin()], dim=-1)


class TimestepEmbedding(nn.Module):
    """sigma -> (temb (..., D), adaLN modulation (..., 6, D)); one per modality, as LingBot-VA."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        D = cfg.d_model
        self.freq_dim = cfg.freq_dim
        self.mlp = nn.Sequential(nn.Linear(cfg.freq_dim, D), nn.SiLU(), nn.Linear(D, D))
        self.to_mod = nn.Linear(D, 6 * D)
        nn.init.zeros_(self.to_mod.weight)  # adaLN-Zero
        nn.init.zeros_(self.to_mod.bias)

    def forward(self, sigma):
        """sigma (...) in [0, 1] -> temb (..., D), mod (..., 6, D). The timestep is 1000 sigma."""
        temb = self.mlp(timestep_features(1000.0 * sigma, self.freq_dim))
        mod = self.to_mod(F.silu(temb))
        return temb, mod.unflatten(-1, (6, -1))  # (..., D), (..., 6, D)


class Rope(nn.Module):
    """3-axis rotary embedding over (frame, row, column) with real-valued coordinates."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        E = cfg.head_dim
        hw = 2 * (E // 6)  # row and column get a third each (even), the frame axis the rest (Wan's split)
        dims = (E - 2 * hw, hw, hw)
        inv = [1.0 / cfg.rope_theta ** (torch.arange(0, d, 2, dtype=torch.float32) / d) for d in dims]
        self.register_buffer("inv_freq", torch.cat(inv), persistent=False)  # (E/2,)
        self.register_buffer("axis", torch.cat([torch.full((d // 2,), a) for a, d in enumerate(dims)]), persistent=False)

    def forward(self, pos):
        """pos (B, L, 3) -> (cos, sin), each (B, 1, L, E/2), broadcast over heads."""
        angles = pos[..., self.axis].float() * self.inv_freq  # (B, L, E/2)
        return angles.cos()[:, None], angles.sin()[:, None]


def apply_rope(x, cs):
    """Rotate channel pairs (2i, 2i+1) of x (B, H, L, E) by the angles of cs = (cos, sin) (B, 1, L, E/2)."""
    cos, sin = cs
    x1, x2 = x[..., 0::2], x[..., 1::2]  # (B, H, L, E/2)
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)  # (B, H, L, E/2, 2)
    return out.flatten(-2)  # (B, H, L, E)


# -----------------------------------------------------------------------------
# the block


class SelfAttention(nn.Module):
    """Multi-head attention over [cached prefix | current tokens | memory tokens] under a dense bool mask."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        D = cfg.d_model
        self.heads = cfg.heads
        self.to_q, self.to_k, self.to_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.norm_q, self.norm_k = nn.RMSNorm(D, eps=1e-6), nn.RMSNorm(D, eps=1e-6)  # over all heads, as Wan
        self.to_out = nn.Linear(D, D)

    def _heads(self, x):
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (B, L, D) -> (B, H, L, E)

    def keys_values(self, x, cs, index=None):
        """x (B, L, D), cs RoPE of its positions -> rotated keys and values, each (B, H, L, E).

        With index (B, L) long, x is a table (U, D) of distinct tokens and token l of row b is x[index[b, l]]: the
        projections run once per table row and are gathered before the (per-position) rotation.
        """
        k, v = self.norm_k(self.to_k(x)), self.to_v(x)
        if index is not None:
            k, v = k[index], v[index]  # (B, L, D)
        return apply_rope(self._heads(k), cs), self._heads(v)

    def forward(self, x, cs, mask, prefix=None, memory=None):
        """x (B, L, D) -> out (B, L, D) and the (k, v) of x, each (B, H, L, E), for a KV cache.

        mask (B|1, L, X) bool over keys [prefix | x | memory], prefix and memory (k, v) pairs or None; or mask a
        `Layout`, with memory (k, v) grouped per segment, each (B, H, S, M, E), and no prefix.
        """
        q = apply_rope(self._heads(self.norm_q(self.to_q(x))), cs)  # (B, H, L, E)
        k, v = self.keys_values(x, cs)
        if isinstance(mask, Layout):
            return self._partitioned(q, k, v, mask, memory), (k, v)
        ks = [t[0] for t in (prefix, (k, v), memory) if t is not None]
        vs = [t[1] for t in (prefix, (k, v), memory) if t is not None]
        out = F.scaled_dot_product_attention(q, torch.cat(ks, 2), torch.cat(vs, 2), attn_mask=mask[:, None])
        return self.to_out(out.transpose(1, 2).flatten(2)), (k, v)  # (B, L, D)

    def _partitioned(self, q, k, v, lay: Layout, memory):
        """Attention of `Layout`: clean queries over clean keys; per segment, noisy queries over [clean | own | memory].

        The noisy queries' softmax is written out over the three key groups, each scored where it lies (all clean
        keys at once, the segment's own noisy tokens and memory per segment): no per-segment copy of the clean
        keys and values is made, which is what the step cost was on CPU (their copy and its backward's zero-fill
        outweighed the attention; `bench/partition.py`). The same attention as one softmax under `mask_noisy`.
        """
        B, H, L, E = q.shape
        S, n = lay.noisy.shape
        kc, vc = k[:, :, lay.clean], v[:, :, lay.clean]  # (B, H, Lc, E)
        Lc = kc.shape[2]
        out_c = F.scaled_dot_product_attention(q[:, :, lay.clean], kc, vc, attn_mask=lay.mask_clean[:, None])
        qn = q[:, :, lay.noisy] * E ** -0.5  # (B, H, S, n, E)
        kn, vn = k[:, :, lay.noisy], v[:, :, lay.noisy]  # (B, H, S, n, E) each segment's own noisy tokens
        scores = [(qn.flatten(2, 3) @ kc.transpose(-1, -2)).unflatten(2, (S, n)),  # (B, H, S, n, Lc)
                  qn @ kn.transpose(-1, -2)]  # (B, H, S, n, n)
        if memory is not None:  # (B, H, S, M, E) each: the memory read for each segment
            scores.append(qn @ memory[0].transpose(-1, -2))  # (B, H, S, n, M)
        w = torch.cat(scores, -1).masked_fill(~lay.mask_noisy[:, None], float("-inf")).softmax(-1)
        out_n = (w[..., :Lc].flatten(2, 3) @ vc + (w[..., Lc:Lc + n] @ vn).flatten(2, 3))  # (B, H, S n, E)
        if memory is not None:
            out_n = out_n + (w[..., Lc + n:] @ memory[1]).flatten(2, 3)
        out = q.new_zeros(B, H, L, E).index_copy(2, lay.clean, out_c).index_copy(2, lay.noisy.flatten(), out_n)  # (B, H, L, E)
        return self.to_out(out.transpose(1, 2).flatten(2))  # (B, L, D)


class CrossAttention(nn.Module):
    """Queries from the tokens, keys/values from the instruction tokens (LingBot-VA's attn2)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        D = cfg.d_model
        self.heads = cfg.heads
        self.to_q, self.to_k, self.to_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.norm_q, self.norm_k = nn.RMSNorm(D, eps=1e-6), nn.RMSNorm(D, eps=1e-6)
        self.to_out = nn.Linear(D, D)

    def forward(self, x, text, text_mask):
        """x (B, L, D), text (B, T, D), text_mask (B, T) bool -> (B, L, D)."""
        h = lambda t: t.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # noqa: E731 (B, L, D) -> (B, H, L, E)
        q, k, v = h(self.norm_q(self.to_q(x))), h(self.norm_k(self.to_k(text))), h(self.to_v(text))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=text_mask[:, None, None, :])
        return self.to_out(out.transpose(1, 2).flatten(2))  # (B, L, D)


class Block(nn.Module):
    """adaLN self-attention, cross-attention to the instruction, adaLN MLP (LingBot-VA's WanTransformerBlock)."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        D = cfg.d_model
        self.norm1 = nn.LayerNorm(D, eps=1e-6, elementwise_affine=False)
        self.attn = SelfAttention(cfg)
        self.norm2 = nn.LayerNorm(D, eps=1e-6)
        self.cross = CrossAttention(cfg)
        self.norm3 = nn.LayerNorm(D, eps=1e-6, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(D, cfg.ffn_mult * D), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.ffn_mult * D, D))
        self.table = nn.Parameter(torch.zeros(6, D))  # learned offsets of the 6 modulations (adaLN-Zero: 0)
        self.memory_norm = nn.LayerNorm(D, eps=1e-6)  # memory tokens -> this block's keys/values

    def memory_kv(self, tokens, cs, index=None):
        """Memory tokens (B, M, D) and their RoPE -> (k, v), each (B, H, M, E). Never cached.
        With index (B, M), tokens is a table (U, D) of distinct ones (`SelfAttention.keys_values`)."""
        return self.attn.keys_values(self.memory_norm(tokens), cs, index)

    def forward(self, x, mod, cs, text, text_mask, mask, prefix=None, memory=None):
        """x (B, L, D), mod (B, L, 6, D) -> x (B, L, D) and the (k, v) of x for a KV cache."""
        shift1, scale1, gate1, shift2, scale2, gate2 = (self.table + mod).unbind(2)  # each (B, L, D)
        a, kv = self.attn(self.norm1(x) * (1 + scale1) + shift1, cs, mask, prefix, memory)
        x = x + gate1 * a
        x = x + self.cross(self.norm2(x), text, text_mask)
        x = x + gate2 * self.mlp(self.norm3(x) * (1 + scale2) + shift2)
        return x, kv


# -----------------------------------------------------------------------------
# the backbone


class Backbone(nn.Module):
    """Embedders, shared blocks and per-modality heads. Knows nothing about episodes, memory state or noise."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.cfg = cfg
        D, C, p = cfg.d_model, cfg.latent_channels, cfg.patch
        self.patch_embed = nn.Linear(C * p * p, D)
        self.action_embed = nn.Linear(cfg.action_dim, D)
        G = cfg.actions_per_token
        if G > 1:  # the noisy chunk packed G actions per token: its own embedder (the clean actions keep theirs)
            self.noisy_action_embed = nn.Linear(G * cfg.action_dim, D)
        self.time_video = TimestepEmbedding(cfg)
        self.time_action = TimestepEmbedding(cfg)
        self.text = TextEncoder(cfg)
        self.rope = Rope(cfg)
        self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.layers)])
        self.norm_out = nn.LayerNorm(D, eps=1e-6, elementwise_affine=False)
        self.table_out = nn.Parameter(torch.zeros(2, D))
        self.video_out = nn.Linear(D, C * p * p)
        self.action_out = nn.Linear(D, G * cfg.action_dim)
        for head in (self.video_out, self.action_out):  # adaLN-Zero: the model starts at v = 0
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    # --- inputs

    def tokenize(self, texts):
        """Instruction strings -> ids (B, T), mask (B, T) on this module's device."""
        ids, mask = tokenize_instruction(texts, self.cfg.text_vocab, self.cfg.text_len)
        dev = self.table_out.device
        return ids.to(dev), mask.to(dev)

    def patchify(self, latents):
        """latents (B, S, V, C, h, w) -> patches (B, S, Lv, C p p), cameras side by side along the width."""
        B, S, V, C, h, w = latents.shape
        p = self.cfg.patch
        x = latents.permute(0, 1, 3, 4, 2, 5).reshape(B, S, C, h, V * w)  # (B, S, C, h, V w)
        x = x.reshape(B, S, C, h // p, p, V * w // p, p)  # (B, S, C, P, p, Q, p)
        return x.permute(0, 1, 3, 5, 2, 4, 6).reshape(B, S, (h // p) * (V * w // p), C * p * p)  # (B, S, Lv, C p p)

    def unpatchify(self, patches):
        """patches (B, S, Lv, C p p) -> latents (B, S, V, C, h, w); inverse of `patchify`."""
        c = self.cfg
        B, S = patches.shape[:2]
        p, h, V, C = c.patch, c.latent_size, c.cameras, c.latent_channels
        w = h
        x = patches.reshape(B, S, h // p, V * w // p, C, p, p)  # (B, S, P, Q, C, p, p)
        x = x.permute(0, 1, 4, 2, 5, 3, 6).reshape(B, S, C, h, V, w)  # (B, S, C, h, V, w)
        return x.permute(0, 1, 4, 2, 3, 5)  # (B, S, V, C, h, w)

    def embed_frames(self, latents):
        """Patch embeddings of latent frames, no timestep or position: (B, S, V, C, h, w) -> (B, S, Lv, D)."""
        return self.patch_embed(self.patchify(latents))

    def _positions_video(self, frame):
        """frame (B, S) float -> (B, S Lv, 3) coordinates (frame, row, column)."""
        c = self.cfg
        P, Q = c.latent_size // c.patch, c.cameras * c.latent_size // c.patch
        rows = torch.arange(P, device=frame.device).repeat_interleave(Q).float()  # (Lv,)
        cols = torch.arange(Q, device=frame.device).repeat(P).float()  # (Lv,)
        B, S = frame.shape
        f = frame[:, :, None].float().expand(B, S, P * Q)  # (B, S, Lv)
        pos = torch.stack([f, rows.expand(B, S, -1), cols.expand(B, S, -1)], dim=-1)  # (B, S, Lv, 3)
        return pos.reshape(B, S * P * Q, 3)  # (B, S Lv, 3)

    def _positions_action(self, frame, n: int | None = None):
        """frame (B, S) float, the segment's frame index k -> (B, S n, 3) for n actions per segment (default J) at
        (k - 1 + m + (r+1)/(J+1), -1, -1) for action j = m J + r: past J, where segment k + m would place it."""
        J = self.cfg.actions_per_segment
        n = J if n is None else n
        offs = (torch.arange(J, device=frame.device).float() + 1) / (J + 1)  # (J,)
        m = torch.arange(-(-n // J), device=frame.device).float()  # segments the n actions reach into
        offs = (m[:, None] + offs).flatten()[:n]  # (n,); m = 0 adds exactly 0: J actions are placed as before
        f = frame[:, :, None].float() - 1 + offs  # (B, S, n)
        neg = torch.full_like(f, -1.0)
        return torch.stack([f, neg, neg], dim=-1).flatten(1, 2)  # (B, S n, 3)

    def video_tokens(self, latents, sigma, frame, segment, noisy: bool) -> Tokens:
        """latents (B, S, V, C, h, w), sigma (B, S) noise level per frame, frame (B, S) RoPE frame coordinate,
        segment (S,) long ids for the mask -> Tokens of S Lv tokens."""
        B, S = sigma.shape
        Lv = self.cfg.tokens_per_frame
        x = self.embed_frames(latents).flatten(1, 2)  # (B, S Lv, D)
        temb, mod = self.time_video(sigma)  # (B, S, D), (B, S, 6, D): one per frame, shared by its tokens
        n = S * Lv
        return Tokens(x, temb.repeat_interleave(Lv, 1), mod.repeat_interleave(Lv, 1), self._positions_video(frame),
                      segment.repeat_interleave(Lv), torch.zeros(n, dtype=torch.bool, device=x.device),
                      torch.full((n,), noisy, dtype=torch.bool, device=x.device))

    def action_tokens(self, actions, sigma, frame, segment, noisy: bool) -> Tokens:
        """actions (B, S, n, A) normalised (n = J clean, or Jh noisy), sigma (B, S), frame (B, S), segment (S,)
        -> Tokens of S n tokens, or of S n / G noisy ones (G = actions_per_token: G consecutive actions per token,
        at the mean of their positions)."""
        B, S, J, A = actions.shape
        pos = self._positions_action(frame, J)  # (B, S J, 3)
        G = self.cfg.actions_per_token if noisy else 1
        if G > 1:
            J //= G
            x = self.noisy_action_embed(actions.reshape(B, S, J, G * A)).flatten(1, 2)  # (B, S J / G, D)
            pos = pos.reshape(B, S * J, G, 3).mean(2)  # (B, S J / G, 3)
        else:
            x = self.action_embed(actions).flatten(1, 2)  # (B, S J, D)
        temb, mod = self.time_action(sigma)  # (B, S, D), (B, S, 6, D)
        n = S * J
        return Tokens(x, temb.repeat_interleave(J, 1), mod.repeat_interleave(J, 1), pos,
                      segment.repeat_interleave(J), torch.ones(n, dtype=torch.bool, device=x.device),
                      torch.full((n,), noisy, dtype=torch.bool, device=x.device))

    # --- the stack

    def memory_rope(self, positions):
        """Memory frame coordinates (B, M) -> RoPE (cos, sin) with row = column = -1."""
        neg = torch.full_like(positions, -1.0)
        return self.rope(torch.stack([positions, neg, neg], dim=-1))

    def memory_kv(self, memory):
        """Per-block (k, v) of memory tokens (tokens (B, M, D), positions (B, M)), each (B, H, M, E): computed once
        per decision at inference and passed to `forward` as memory_kv for every denoising step."""
        cs = self.memory_rope(memory[1])
        return [block.memory_kv(memory[0], cs) for block in self.blocks]

    def forward(self, tokens: Tokens, mask, text, text_mask, prefix=None, memory=None, memory_kv=None):
        """Run the blocks.

        tokens: L current tokens; mask (B|1, L, X) bool over keys [prefix | current | memory];
        text (B, T, D) encoded instruction, text_mask (B, T); prefix: per-block (k, v) of cached clean tokens,
        each (B, H, Lc, E), or None; memory: (tokens (B, M, D), positions (B, M)) or None. Or mask a `Layout`
        (training fast path, `partition`), with memory grouped per segment: (tokens (B, S, M, D), positions (B, S, M)),
        or (unique (U, D), positions (B, S, M), index (B, S, M)) with token (b, s, m) = unique[index[b, s, m]].
        memory_kv: per-block (k, v) from `memory_kv`, instead of memory (dense masks only).
        Returns hidden (B, L, D) after the output adaLN norm, and per-block (k, v) of the current tokens.
        """
        cs = self.rope(tokens.pos)
        grouped = isinstance(mask, Layout)
        mem_index = None
        if memory is not None:
            mem_tokens, mem_pos = memory[:2]
            S = mem_pos.shape[1] if grouped else None
            if grouped:  # (B, S, M, ...) -> one flat sequence for the projections, regrouped below
                mem_pos = mem_pos.flatten(1, 2)  # (B, S M)
                if len(memory) == 3:
                    mem_index = memory[2].flatten(1, 2)  # (B, S M) into the table mem_tokens (U, D)
                else:
                    mem_tokens = mem_tokens.flatten(1, 2)  # (B, S M, D)
            mem_cs = self.memory_rope(mem_pos)
        x, kvs = tokens.x, []
        for i, block in enumerate(self.blocks):
            mem_kv = memory_kv[i] if memory_kv is not None else None
            if memory is not None:
                mem_kv = block.memory_kv(mem_tokens, mem_cs, mem_index)  # each (B, H, M', E)
                if grouped:
                    mem_kv = tuple(t.unflatten(2, (S, -1)) for t in mem_kv)  # (B, H, S, M, E)
            x, kv = block(x, tokens.mod, cs, text, text_mask, mask,
                          prefix[i] if prefix is not None else None, mem_kv)
            kvs.append(kv)
        shift, scale = (self.table_out + tokens.temb[:, :, None]).unbind(2)  # (B, L, D) each
        return self.norm_out(x) * (1 + scale) + shift, kvs

    # --- heads

    def video_head(self, hidden):
        """hidden (B, S Lv, D) of video tokens -> velocity (B, S, V, C, h, w)."""
        B = hidden.shape[0]
        out = self.video_out(hidden).reshape(B, -1, self.cfg.tokens_per_frame, self.video_out.out_features)  # (B, S, Lv, C p p)
        return self.unpatchify(out)  # (B, S, V, C, h, w)

    def action_head(self, hidden):
        """hidden (B, S Jh / G, D) of noisy action tokens -> velocity (B, S, Jh, A)."""
        B = hidden.shape[0]
        return self.action_out(hidden).reshape(B, -1, self.cfg.chunk_actions, self.cfg.action_dim)  # (B, S, Jh, A)
