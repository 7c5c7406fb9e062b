"""Closed-loop inference of the world action model: `StreamingPolicy`, chunk-wise autoregressive prediction on a
sliding-window KV cache of real observations, plus memory (eq:wam_conditioned_prediction).

`WorldActionModel.stream` makes one. It runs the network of dimwam/wam.py on the cache and gives, on the same
inputs and noise, the same predictions as the training forward (tests/test_wam.py checks it). The segment and
shape conventions are dimwam/wam.py's.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from dimwam.flow import euler_sample, velocity_from_sample
from dimwam.masks import Tokens, block_mask, cat_tokens, hide_history, memory_mask
from dimwam.wam import WorldActionModel


class _CacheEntry(NamedTuple):
    """Per-block (k, v) of one segment's clean tokens, each (B, H, n, E), with their mask metadata (n,)."""

    kv: list
    segment: torch.Tensor
    action: torch.Tensor


class StreamingPolicy:
    """Chunk-wise autoregressive inference on a sliding-window KV cache of clean tokens, plus memory.

    Per decision: `observe(latent_frame, actions_executed)` with the newest real frame and the J actions executed
    since the previous one (None for the first frame), then `predict(...)` for the imagined next frame and the
    next J H actions (H = backbone.action_horizon), of which it returns the first E J to execute (E =
    flow.execute_segments): observe every segment, predict every E. Memory tokens condition the noisy tokens only
    and never enter the cache.
    """

    def __init__(self, model: WorldActionModel, instruction, batch: int, action_history: bool = True):
        self.model, self.B, self.action_history = model, batch, action_history
        self.cfg = model.cfg
        with torch.no_grad():
            self.text, self.text_mask = model.encode_instruction(instruction, batch)
        self.cache: list[_CacheEntry] = []  # the last W-1 real segments
        self.pred: _CacheEntry | None = None  # the imagined frame of the current decision, until the next observe
        self.memory = model.dhem.init_state(batch) if model.dhem is not None else None
        self.t = 0  # segments observed so far = index of the next segment

    @property
    def device(self):
        return self.model.action_low.device

    def _prefix(self, i, with_pred: bool):
        """Cached clean keys/values visible from segment i: per-block (k, v) and their metadata."""
        W = self.cfg.backbone.window
        entries = [e for e in self.cache if e.segment[0] > i - W]
        if with_pred and self.pred is not None:
            entries.append(self.pred)
        if not entries:
            return None, torch.zeros(0, dtype=torch.long, device=self.device), torch.zeros(0, dtype=torch.bool, device=self.device)
        kv = [(torch.cat([e.kv[l][0] for e in entries], 2), torch.cat([e.kv[l][1] for e in entries], 2))
              for l in range(len(entries[0].kv))]
        return kv, torch.cat([e.segment for e in entries]), torch.cat([e.action for e in entries])

    def _memory(self, i):
        """The readout of M_i and its per-block keys/values, once per decision; None without memory."""
        if self.model.dhem is None:
            return None
        readout = self.model.dhem.read(self.memory, float(i))  # eq:memory_readout at pi_cur = i
        return readout, self.model.backbone.memory_kv((readout.tokens, readout.positions))

    def _run(self, tok: Tokens, i, prefix, memory=None):
        """Run tokens of segment i against a `_prefix` of the cache, and memory (`_memory`) if given
        -> hidden (B, L, D), per-block kv of the tokens."""
        kv, pseg, pact = prefix
        kseg, kact = torch.cat([pseg, tok.segment]), torch.cat([pact, tok.action])
        knoisy = torch.cat([torch.zeros_like(pact), tok.noisy])
        mask = block_mask(tok.segment, tok.action, tok.noisy, kseg, kact, knoisy, self.cfg.backbone.window)[None]
        if not self.action_history:
            mask = mask & ~hide_history(tok.segment, tok.action, tok.noisy, kseg, kact, knoisy,
                                        self.cfg.objective.history_actions)[None]
        mem_kv = None
        if memory is not None:
            readout, mem_kv = memory
            M = readout.tokens.shape[1]
            mseg = torch.full((M,), i, dtype=torch.long, device=self.device)
            mask = torch.cat([mask.expand(self.B, -1, -1), memory_mask(tok.segment, tok.noisy, mseg, readout.mask)], 2)
        return self.model.backbone(tok, mask, self.text, self.text_mask, prefix=kv, memory_kv=mem_kv)

    def _check_frame(self, latent_frame):
        c = self.cfg.backbone
        want = (self.B, c.cameras, c.latent_channels, c.latent_size, c.latent_size)
        if tuple(latent_frame.shape) != want:
            raise ValueError(f"latent_frame must be {want} (B, V, C, h, w), got {tuple(latent_frame.shape)}")

    @torch.no_grad()
    def observe(self, latent_frame, actions_executed=None):
        """Write a real observation: latent frame (B, V, C, h, w) and the raw actions (B, J, A) executed since the
        previous observation (None for the first frame). Fills the KV cache and writes the memory."""
        m, c, i = self.model, self.cfg.backbone, self.t
        self._check_frame(latent_frame)
        dev = self.device
        if i == 0:
            if actions_executed is not None:
                raise ValueError("the first observation has no executed actions before it: pass actions_executed=None")
            a = torch.zeros(self.B, c.actions_per_segment, c.action_dim, device=dev)  # the cold-start chunk
        else:
            if actions_executed is None:
                raise ValueError(f"observation {i} needs the {c.actions_per_segment} actions executed since the last one")
            a = m.normalize_actions(torch.as_tensor(actions_executed, dtype=torch.float32, device=dev))
            if tuple(a.shape) != (self.B, c.actions_per_segment, c.action_dim):
                raise ValueError(f"actions_executed must be {(self.B, c.actions_per_segment, c.action_dim)}, got {tuple(a.shape)}")
        z = latent_frame.to(dev).float()[:, None]  # (B, 1, V, C, h, w)
        f = torch.full((self.B, 1), float(i), device=dev)
        seg = torch.tensor([i], device=dev)
        zero = torch.zeros(self.B, 1, device=dev)
        bb = m.backbone
        tok = cat_tokens([bb.video_tokens(z, zero, f, seg, False), bb.action_tokens(a[:, None], zero, f, seg, False)])
        _, kv = self._run(tok, i, self._prefix(i, with_pred=False))
        self.cache.append(_CacheEntry(kv, tok.segment, tok.action))
        self.cache = self.cache[-(c.window - 1):] if c.window > 1 else []
        if m.dhem is not None:  # memory is written from real observations only
            self.memory = m.dhem.write(self.memory, m.event_features(z)[:, 0], i)
        self.pred = None
        self.t += 1

    @torch.no_grad()
    def predict(self, steps_video: int | None = None, steps_action: int | None = None, skip_video: bool | None = None,
                generator: torch.Generator | None = None, noise_scale: float = 1.0):
        """Imagine frame i and denoise the next J H actions (eq:wam_conditioned_prediction; H = 1: the next J).

        skip_video: do not imagine frame i, the actions do not see it (Fast-WAM); None: skip when the model was
        trained with skip_video_prob = 1, i.e. its actions never saw an imagined frame.
        Noise is drawn from `generator` (CPU), video first, then actions, each time (also when skip_video), and
        multiplied by `noise_scale` (the sampling temperature: 1 samples the learned distribution, 0 integrates
        from its centre, a deterministic chunk; the same draws are made whatever the scale).
        Returns (latents (B, V, C, h, w) or None when skip_video, the raw actions to execute (B, E J, A), extras)
        with extras: "chunk" the whole raw chunk (B, Jh, A) (its actions past E J are not executed: the driver logs
        them), "segment" i, "memory" the MemoryState M_i, "readout", "progress" (B, P) probabilities or None,
        "noise_video" and "noise_action" (B, Jh, A).
        """
        m, c, fl, i = self.model, self.cfg.backbone, self.cfg.flow, self.t
        if i == 0:
            raise ValueError("observe() the first frame before predict()")
        if skip_video is None:
            skip_video = self.cfg.objective.actions_skip_video
        dev, B = self.device, self.B
        steps_video = fl.steps_video if steps_video is None else steps_video
        steps_action = fl.steps_action if steps_action is None else steps_action
        if not noise_scale >= 0:
            raise ValueError(f"noise_scale must be >= 0, got {noise_scale}")
        noise_v = torch.randn((B, c.cameras, c.latent_channels, c.latent_size, c.latent_size), generator=generator)
        noise_a = torch.randn((B, c.chunk_actions, c.action_dim), generator=generator)
        noise_v, noise_a = (noise_scale * noise_v).to(dev), (noise_scale * noise_a).to(dev)
        if self.cfg.objective.action_regression:  # as trained: one step from the noise's mean, x = -v(0, 1)
            steps_action, noise_a = 1, torch.zeros_like(noise_a)
        memory = self._memory(i)
        readout = memory[0] if memory is not None else None
        f = torch.full((B, 1), float(i), device=dev)
        seg = torch.tensor([i], device=dev)
        bb = m.backbone
        self.pred = None
        history = self._prefix(i, with_pred=False)  # the real segments in the window, concatenated once

        latents = None
        if not skip_video:
            def velocity_video(x, sigma):
                hidden, _ = self._run(bb.video_tokens(x[:, None], sigma[:, None], f, seg, True), i, history, memory)
                return bb.video_head(hidden)[:, 0]

            latents = euler_sample(velocity_video, noise_v, steps_video, fl.shift_video)  # (B, V, C, h, w)
            tok = bb.video_tokens(latents[:, None], torch.zeros(B, 1, device=dev), f, seg, False)
            _, kv = self._run(tok, i, history)  # the imagined frame as clean tokens, for the actions to see
            self.pred = _CacheEntry(kv, tok.segment, tok.action)
        context = self._prefix(i, with_pred=True)

        def velocity_action(x, sigma):
            hidden, _ = self._run(bb.action_tokens(x[:, None], sigma[:, None], f, seg, True), i, context, memory)
            out = bb.action_head(hidden)[:, 0]
            return velocity_from_sample(x, out, sigma) if fl.action_prediction == "sample" else out

        actions = euler_sample(velocity_action, noise_a, steps_action, fl.shift_action)  # (B, Jh, A) normalised
        progress = None
        if readout is not None and self.cfg.progress_head:
            progress = m.dhem.progress(readout).softmax(-1)
        chunk = m.denormalize_actions(actions)  # (B, Jh, A)
        extras = {"chunk": chunk, "segment": i, "memory": self.memory, "readout": readout, "progress": progress,
                  "noise_video": noise_v, "noise_action": noise_a}
        return latents, chunk[:, :fl.execute_segments * c.actions_per_segment], extras
