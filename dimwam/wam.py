"""The world action model: a LingBot-VA backbone with optional DHEM memory (paper Sec. III,
docs/design.md, "Model").

`WorldActionModel.loss` is the teacher-forced training objective (eq:complete_objective) over windows of
episodes; `WorldActionModel.stream` returns a `StreamingPolicy` (dimwam/stream.py) for closed-loop use
(eq:wam_conditioned_prediction) that runs the same network on a sliding-window KV cache of real observations and
gives, on the same inputs and noise, the same predictions as the training forward (tests/test_wam.py checks it).

Segments. An episode's frames are rendered every J control steps; frame k is the observation before action J k.
Segment k holds latent frame k (block 2k) and the J actions that lead to it, J(k-1) .. J k - 1 (block 2k+1);
segment 0's action chunk is a zero "cold start" chunk (as LingBot-VA's first chunk), carrying no loss. At decision
segment i the model has observed frames 0..i-1 and executed actions up to J(i-1) - 1; it imagines frame i, writes
the imagined frame into its cache as clean tokens, and denoises the next J actions J(i-1) .. J i - 1 (the ones that
lead from the last real frame to the imagined one) while seeing it; so the noisy actions of segment k see the
clean video of segment k, the model's own prediction at inference and the real frame in training
(docs/design.md, "Model"). With an action horizon H = backbone.action_horizon > 1, the noisy action tokens of
segment k carry J H actions, J(k-1) .. J(k-1+H) - 1: the J leading to frame k, then those of segments k+1 ..
k+H-1; the clean (executed) action tokens stay J per segment.
Memory M_i holds the writes of the real frames 0..i-1, i.e. everything observed; its readout conditions the noisy
video and action tokens of segment i at RoPE coordinate pi_cur = i.

Shape key: B batch, F frames of an episode prefix, S segments of a training window, V cameras, C latent channels,
h x w latent size, J actions per segment, Jh = J x action_horizon actions of a predicted chunk, A action dim,
Ta control steps, Lv video tokens per frame, D width, K banks, N slots, M = N K memory tokens, T instruction tokens,
H heads, E head dim, P progress bins.

Design choices (where the paper is silent; docs/design.md, "Model", lists the deviations):
- Event features X_i (eq:bank_conditioned_extraction) are the backbone's patch embeddings of the real latent
  frame i plus a learned embedding of the patch position: cheap enough to recompute from frame 0 of every episode
  at every training step (the transformer's hidden states would need the whole episode history), and the position
  embedding lets the position-blind attention pooling of the writer tell where in the image something is.
- Four-segment truncated backpropagation: the loss at segment i has gradient into the last `truncation` memory
  writes (frames i-4 .. i-1, the four latest real observations) and none into earlier ones. `memory_readouts`
  runs the whole write chain without gradient, then recomputes the last four writes of every segment from the
  detached state M_{i-4}; Algorithm 1 is deterministic, so the values are those of the full chain.
- Noisy-history augmentation (p = 0.5, LingBot-VA): per sample, the clean video of the window is re-noised with a
  level drawn per frame from the shifted lower half of the schedule, and that level feeds the clean tokens' adaLN.
- Clean-KV dropout (0.3): each clean token of the window is dropped, independently, from the attention context of
  the later segments' tokens (it stays visible inside its own segment, so no query loses all its keys).
- Fast-WAM option: with skip_video_prob > 0, the noisy actions of a segment sometimes do not see its clean video,
  which makes `predict(skip_video=True)` (no video denoising at test time) in distribution.
- Action-history dropout (not in the paper; a deviation for from-scratch training on 50 demonstrations): with
  action_history_dropout > 0, a training window sometimes hides its clean action tokens (the executed actions),
  except the latest executed action before each segment (the arm's commanded position, what a behaviour-
  cloning policy gets as proprioception; it sees no other action), so the motion must come from what the
  cameras show (objective.history_actions > 1 keeps that many latest executed actions, up to the whole latest
  chunk: the latest motion as well as the position); the streaming policy runs the same way with `stream(..., action_history=False)`. Measured
  cause (diagnostics/action_sensitivity.py): without it the actions follow the executed-action history and ignore
  the frames (behaviour cloning's "copycat" problem; ChauffeurNet's past-motion dropout is the same remedy).
- Actions enter the model normalised to [-1, 1] by per-dimension bounds stored as buffers (`set_action_stats`,
  e.g. 1%/99% quantiles as LingBot-VA); `loss` takes raw actions and `StreamingPolicy` returns raw actions.
- Action regression (`objective.action_regression`, not in the paper; a rung of issue 22's ladder): the action
  chunk is trained at noise level 1 with the noise at its mean, so the velocity target is -x and the loss an MSE
  on the actions, and `predict` integrates one Euler step from zero noise, x = -v(0, 1): the same network and
  interface, a regressed chunk instead of a denoised one (the behaviour-cloning reference learned the motor skill
  regressed and lost it denoised, docs/results.md).
- Clean-chunk prediction (`flow.action_prediction = "sample"`, not LingBot-VA's; dimwam/flow.py): the action
  head predicts the clean chunk x^ at its noise level, the loss is the MSE to x, and `predict` integrates the
  implied velocity (x_s - x^) / s with the same Euler steps; the video head keeps the velocity.
- Loss reductions: video MSE averaged per frame, then over segments; action MSE averaged over the valid actions
  of each segment, then over segments (LingBot-VA's per-frame normalisation); both exclude segment 0.
- Action horizon (`backbone.action_horizon` H, `flow.execute_segments` E; not in LingBot-VA's recipe as this
  project implements it, H = E = 1; the paper predicts "over prediction horizon H" without fixing it): segment k's
  noisy chunk is the J H actions from J(k-1), and a decision executes its first E J (`StreamingPolicy.predict`),
  the rest logged; the policy observes every segment and decides every E. The noisy actions see what they see at
  H = 1 (the mask is by segment and block, not by token count); action j = m J + r of the chunk sits at RoPE
  frame coordinate k - 1 + m + (r + 1)/(J + 1), where segment k + m places it. Training targets past the window's
  last frame come from the episode (`batch_windows` carries (H - 1) J more actions); past the episode's end they
  are padding, out of the loss. Measured reason (docs/results.md, the ladder): the behaviour-cloning reference
  completes put_back_block's first two stages in 20/20 and 20/20 rollouts with 16-action chunks, 8 executed, in
  17/20 and 12/20 with 4-action chunks, all executed; the world action model at J = 4 in 15/20 and 12/20.
- Progress targets use i over the episode's T frames: y_i = min(floor(B i / (T - 1)), B - 1) (eq:progress_loss).
"""

from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from dimwam.actions import ActionBounds
from dimwam.backbone import Backbone
from dimwam.config import ModelConfig
from dimwam.flow import add_noise, sample_sigma, velocity_target
from dimwam.masks import block_mask, cat_tokens, hide_history, memory_mask, partition
from dimwam.memory import (
    DHEM, MemoryReadout, MemoryState, diversity_loss, progress_loss, progress_targets, write_events,
)

if TYPE_CHECKING:
    from dimwam.stream import StreamingPolicy

# batch keys of `WorldActionModel.loss`
LATENTS = "latents"  # (B, F, V, C, h, w) float: standardised latents of frames 0..F-1 of each episode
ACTIONS = "actions"  # (B, Ta, A) float: raw actions by control step; frame k is observed before action J k; the
# targets reach action J (F - 2 + H) - 1 with H = backbone.action_horizon (missing ones are padding, out of the loss)
ACTION_MASK = "action_mask"  # (B, Ta) bool, optional: True for real (not padded) actions
NUM_FRAMES = "num_frames"  # (B,) long, optional: real frames per row (default F)
EPISODE_FRAMES = "episode_frames"  # (B,) long, optional: frames of the whole episode (default NUM_FRAMES)
START = "start"  # (B,) long, optional: first segment of each training window (default 0)
INSTRUCTION = "instruction"  # str, or list of B str


def action_blocks(actions, frames: int, J: int, mask=None, horizon: int = 1):
    """Group control-step actions into segments: block k = actions J(k-1) .. J(k-1+horizon) - 1, block 0 = the zero
    cold-start chunk followed (horizon > 1) by actions 0 .. J(horizon-1) - 1.

    actions (B, Ta, A), mask (B, Ta) bool or None -> blocks (B, F, J horizon, A), valid (B, F, J horizon) bool.
    Actions that no block reaches are dropped (horizon 1: those after the last frame, which lead to no observed
    frame); missing ones are padding (invalid). The first J of a block are the actions leading to its frame.
    """
    B, Ta, A = actions.shape
    need = (frames - 2 + horizon) * J
    mask = torch.ones(B, Ta, dtype=torch.bool, device=actions.device) if mask is None else mask.bool()
    a = F.pad(actions, (0, 0, 0, max(0, need - Ta)))[:, :need]  # (B, (F-2+horizon) J, A)
    m = F.pad(mask, (0, max(0, need - Ta)))[:, :need]  # (B, (F-2+horizon) J)
    a = torch.cat([a.new_zeros(B, J, A), a], dim=1)  # (B, (F-1+horizon) J, A): the cold start first
    m = torch.cat([m.new_zeros(B, J), m], dim=1)  # (B, (F-1+horizon) J)
    if horizon == 1:
        return a.reshape(B, frames, J, A), m.reshape(B, frames, J)  # (B, F, J, A), (B, F, J)
    at = (J * torch.arange(frames, device=a.device)[:, None] + torch.arange(J * horizon, device=a.device)).flatten()
    return a[:, at].reshape(B, frames, J * horizon, A), m[:, at].reshape(B, frames, J * horizon)  # (B, F, Jh, A)


def _select(apply, new: MemoryState, old: MemoryState) -> MemoryState:
    """Per batch row: new where apply (B,) else old."""
    w = lambda x: apply.reshape(-1, *([1] * (x.dim() - 1)))  # noqa: E731
    return MemoryState(*(torch.where(w(n), n, o) for n, o in
                         zip((new.tokens, new.time, new.mass, new.valid), (old.tokens, old.time, old.mass, old.valid))))


def _rows(state: MemoryState, keep) -> MemoryState:
    """The batch rows of a state where keep (B,) is True."""
    return MemoryState(state.tokens[keep], state.time[keep], state.mass[keep], state.valid[keep])


class MemoryRead(NamedTuple):
    """Memory readouts of S segments: tokens (B, S, M, D), positions (B, S, M), mask (B, S, M); state M_i as a
    MemoryState of B S rows (gradient through the last writes); progress logits (B, S, P) or None; and, when
    de-duplicated, the distinct tokens (U, D) with index (B, S, M) long: tokens[b, s, m] == unique[index[b, s, m]],
    the same value reached by the same computation (so a gather of `unique` has the same gradients too)."""

    tokens: torch.Tensor
    positions: torch.Tensor
    mask: torch.Tensor
    state: MemoryState
    progress_logits: torch.Tensor | None
    unique: torch.Tensor | None = None
    index: torch.Tensor | None = None


class _EventIds:
    """Integer names of memory events in `memory_readouts`, carried through Algorithm 1 by its slot maps.

    Two slots share a name only if they hold the same tensor computed the same way: an event of the no-gradient
    chain (one name per written candidate and per merge, shared by every window row that starts from it); a
    candidate written with gradient (one name per episode row, frame and bank: every window row gathers the same
    candidate tensor); a merge made with gradient (one name per window row, write and bank, never shared). Empty
    slots are -1. Names of the three kinds never collide.
    """

    def __init__(self, B, S, K, N, Fr, device):
        self.B, self.S, self.K, self.N, self.Fr, self.device = B, S, K, N, Fr, device
        self.grad_base = 2 * Fr * B * K  # after every chain name
        self.merge_base = self.grad_base + B * Fr * K

    def empty(self, rows):
        return torch.full((rows, self.K, self.N), -1, dtype=torch.long, device=self.device)

    @staticmethod
    def _pool(old, new, merge, src):
        """Names of the pool [old slots | e_new | e_pq] -> names after the write with slot map src (R, K, N)."""
        return torch.cat([old, new[..., None], merge[..., None]], dim=-1).gather(-1, src)

    def chain_write(self, old, src, j: int):
        """Names after the chain's write of frame j (rows = episode rows B)."""
        new = 2 * j * self.B * self.K + torch.arange(self.B * self.K, device=self.device).view(self.B, self.K)
        return self._pool(old, new, new + self.B * self.K, src)

    def grad_write(self, old, src, j, r: int):
        """Names after write r (0..truncation-1) with gradient of frames j (B, S) (rows = B S window rows)."""
        k = torch.arange(self.K, device=self.device)
        b = torch.arange(self.B, device=self.device)[:, None]  # (B, 1)
        new = self.grad_base + ((b * self.Fr + j).flatten()[:, None] * self.K + k)  # (B S, K)
        row = torch.arange(self.B * self.S, device=self.device)[:, None]
        merge = self.merge_base + ((r * self.B * self.S + row) * self.K + k)  # (B S, K)
        return self._pool(old, new, merge, src)


class WorldActionModel(ActionBounds):
    """Backbone + optional DHEM; `loss` for training, `stream` for closed-loop prediction."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        b = cfg.backbone
        self.backbone = Backbone(b)
        self.dhem = DHEM(cfg.memory) if cfg.memory is not None else None
        if self.dhem is not None:  # where-in-the-image of each event feature token (see the module docstring)
            self.event_pos = nn.Parameter(torch.randn(b.tokens_per_frame, b.d_model) * 0.02)
        self.dedupe_memory = True  # training: key/value projections once per distinct event (exact; see MemoryRead)
        self._init_action_bounds(b.action_dim)  # raw actions <-> [-1, 1] (dimwam/actions.py)

    # --- memory

    def event_features(self, latents):
        """Real latent frames (B, F, V, C, h, w) -> memory event features X (B, F, Lv, D)."""
        return self.backbone.embed_frames(latents) + self.event_pos

    def memory_readouts(self, features, segments) -> MemoryRead:
        """Memory M_i and its readout R_i for every segment i of `segments`, by truncated backpropagation.

        features (B, F, Lv, D): event features of frames 0..F-1; segments (B, S) long with i <= F: M_i holds the
        writes of frames 0..i-1. The loss at segment i reaches the writes of frames i-truncation .. i-1 only.
        With `dedupe_memory`, the readout also names each token's event (`_EventIds`), so that the backbone
        projects every distinct event once instead of once per segment (same values and gradients).
        """
        dhem, trunc = self.dhem, self.cfg.objective.truncation
        tau = dhem.cfg.decay
        B, Fr = features.shape[:2]
        S = segments.shape[1]
        K, N = dhem.cfg.banks, dhem.cfg.slots
        first = (segments - trunc).clamp_min(0)  # (B, S) first write that carries gradient
        lo = int(first.min())  # frames before lo can get no gradient: extract their candidates without a graph
        with torch.no_grad():
            early = dhem.writer(features[:, :lo].flatten(0, 1)).unflatten(0, (B, lo))  # (B, lo, K, D)
        late = dhem.writer(features[:, lo:].flatten(0, 1)).unflatten(0, (B, Fr - lo))  # (B, F-lo, K, D)
        cands = torch.cat([early, late], dim=1)  # (B, F, K, D)
        ids = _EventIds(B, S, K, N, Fr, segments.device)
        chain, chain_ids = [dhem.init_state(B)], [ids.empty(B)]  # M_0 .. M_max(first), no gradient
        with torch.inference_mode():  # (cheaper than no_grad; the stacked states below are ordinary tensors)
            detached = cands.detach()
            for j in range(int(first.max())):
                state, src = write_events(chain[-1], detached[:, j], j, tau=tau, return_src=True)
                chain.append(state)
                chain_ids.append(ids.chain_write(chain_ids[-1], src, j))
        rows = torch.arange(B, device=segments.device)[:, None]
        stacked = [torch.stack([getattr(m, f) for m in chain], 1)[rows, first].flatten(0, 1)  # (B S, K, N, ...)
                   for f in ("tokens", "time", "mass", "valid")]
        state = MemoryState(*stacked)  # M_{i - trunc}, detached: the truncation boundary
        event = torch.stack(chain_ids, 1)[rows, first].flatten(0, 1)  # (B S, K, N) event ids of M_{i - trunc}
        for r in range(trunc):  # alg:memory_update on the last `trunc` real frames, with gradient
            j = first + r  # (B S) frame written at this step
            cand = cands[rows, j.clamp(max=Fr - 1)].flatten(0, 1)  # (B S, K, D)
            new, src = write_events(state, cand, j.flatten().to(cand.dtype), tau=tau, return_src=True)  # alg:memory_update
            apply = (j < segments).flatten()  # only writes of frames before segment i
            state = _select(apply, new, state)
            event = torch.where(apply[:, None, None], ids.grad_write(event, src, j.clamp(max=Fr - 1), r), event)
        readout: MemoryReadout = dhem.read(state, segments.flatten().float())  # eq:memory_readout, pi_cur = i
        logits = dhem.progress(readout).unflatten(0, (B, S)) if self.cfg.progress_head else None  # (B, S, P)
        M = readout.tokens.shape[1]
        unique, index = None, None
        if self.dedupe_memory:
            event = event.transpose(1, 2).reshape(B * S * M)  # readout order: slot-major, bank-minor
            event = event.masked_fill(~readout.mask.flatten(), -1)  # every invalid slot reads as the zero token
            _, inv = torch.unique(event, return_inverse=True)  # (B S M,) distinct event of each token
            at = torch.arange(inv.numel(), device=inv.device)
            rep = torch.full((int(inv.max()) + 1,), inv.numel(), device=inv.device).scatter_reduce(
                0, inv, at, reduce="amin")  # (U,) first token of each event
            unique, index = readout.tokens.flatten(0, 1)[rep], inv.view(B, S, M)  # (U, D), (B, S, M)
        return MemoryRead(readout.tokens.reshape(B, S, M, -1), readout.positions.reshape(B, S, M),  # (B, S, M, D)
                          readout.mask.reshape(B, S, M), state, logits, unique, index)  # (B, S, M)

    # --- the teacher-forced forward

    def denoise_window(self, frame, noisy_video, sigma_video, clean_video, clean_sigma, noisy_action, sigma_action,
                       clean_action, text, text_mask, memory: MemoryRead | None = None, clean_keep=None,
                       hide_video=None, hide_actions=None, dense: bool = False):
        """One transformer pass over [noisy video | clean video | noisy action | clean action] of S segments.

        frame (B, S) long: consecutive absolute segment indices (RoPE frame coordinates and pi_cur);
        noisy_video, clean_video (B, S, V, C, h, w), noisy_video None for no noisy video tokens;
        sigma_video, clean_sigma (B, S) adaLN noise levels;
        noisy_action (B, S, Jh, A), clean_action (B, S, J, A) normalised; sigma_action (B, S); text (B, T, D), text_mask (B, T);
        memory: readouts of the S segments or None; clean_keep (B, S Lv + S J) bool or None: clean-KV dropout over
        [clean video | clean action] tokens (False hides the token from later segments); hide_video (B, S) bool or
        None: these segments' noisy actions do not see their clean video (Fast-WAM training); hide_actions (B,) bool
        or None: in these rows the clean action tokens are hidden but for each segment's latest executed action
        (action-history dropout, `hide_history`); dense: use the dense
        mask (the reference) instead of its exact `partition` (the fast path; tests check they agree).
        Returns the predictions of the noisy tokens: video (B, S, V, C, h, w) or None, actions (B, S, Jh, A).
        """
        bb, c = self.backbone, self.cfg.backbone
        B, S = frame.shape
        seg = torch.arange(S, device=frame.device)  # window-relative segment ids for the mask
        f = frame.float()
        nv, na = S * c.tokens_per_frame, S * c.noisy_action_tokens  # noisy video and noisy action tokens
        # noisy_video None: no noisy video tokens (nothing but their own outputs sees them: the noisy actions are
        # another block), the exact action predictions at two thirds of the tokens; the video output is None
        o = nv if noisy_video is not None else 0  # where the clean video starts
        tok = cat_tokens(([bb.video_tokens(noisy_video, sigma_video, f, seg, True)] if o else [])
                         + [bb.video_tokens(clean_video, clean_sigma, f, seg, False),
                            bb.action_tokens(noisy_action, sigma_action, f, seg, True),
                            bb.action_tokens(clean_action, torch.zeros_like(sigma_action), f, seg, False)])
        mask = block_mask(tok.segment, tok.action, tok.noisy, tok.segment, tok.action, tok.noisy, c.window)[None]
        if clean_keep is not None:  # clean-KV dropout, history only
            keep = torch.ones(B, tok.x.shape[1], dtype=torch.bool, device=f.device)
            keep[:, o:o + nv] = clean_keep[:, :nv]
            keep[:, o + nv + na:] = clean_keep[:, nv:]
            later = tok.segment[:, None] > tok.segment[None, :]  # (L, L)
            mask = mask & ~(later[None] & ~keep[:, None, :])
        if hide_video is not None:  # noisy actions of these segments without their own clean video
            own = ((tok.noisy & tok.action)[:, None] & (~tok.noisy & ~tok.action)[None, :]
                   & (tok.segment[:, None] == tok.segment[None, :]))  # (L, L)
            mask = mask & ~(own[None] & hide_video[:, tok.segment][:, :, None])
        if hide_actions is not None:  # action-history dropout, per row
            hidden = hide_history(tok.segment, tok.action, tok.noisy, tok.segment, tok.action, tok.noisy,
                                  self.cfg.objective.history_actions)  # (L, L)
            mask = mask & ~(hidden[None] & hide_actions[:, None, None])
        mem, mmask = None, None
        if memory is not None:
            M = memory.tokens.shape[2]
            mmask = memory_mask(tok.segment, tok.noisy, seg.repeat_interleave(M), memory.mask.flatten(1))  # (B, L, S M)
            mem = (memory.tokens, memory.positions)  # (B, S, M, D), (B, S, M) grouped per segment
            if memory.index is not None and not dense:  # each distinct event projected once (backbone.forward)
                mem = (memory.unique, memory.positions, memory.index)
        if dense:  # the reference: one attention over [sequence | all memory] under the dense mask
            if memory is not None:
                mask = torch.cat([mask.expand(B, -1, -1), mmask], dim=2)
                mem = (mem[0].flatten(1, 2), mem[1].flatten(1, 2))  # (B, S M, D), (B, S M)
        else:  # the same attention, re-partitioned to skip the keys the mask hides (backbone.partition)
            mask = partition(tok, mask, mmask, S)
        hidden, _ = bb(tok, mask, text, text_mask, memory=mem)
        return (bb.video_head(hidden[:, :nv]) if o else None), bb.action_head(hidden[:, o + nv:o + nv + na])

    def encode_instruction(self, instruction, batch: int):
        """str or list of B str -> text (B, T, D), mask (B, T)."""
        texts = [instruction] * batch if isinstance(instruction, str) else list(instruction)
        if len(texts) != batch:
            raise ValueError(f"got {len(texts)} instructions for a batch of {batch}")
        ids, mask = self.backbone.tokenize(texts)
        return self.backbone.text(ids), mask

    # --- the objective

    def loss(self, batch: dict, generator: torch.Generator | None = None):
        """eq:complete_objective over a batch of episode windows -> (total, {term: detached scalar}).

        batch: see the key constants at the top of this file. Each row is an episode prefix starting at frame 0
        (memory is carried from there); the transformer sees the window of S = objective.segments segments from
        batch[START]. generator draws the noise levels, noise and augmentation masks (CPU generator).
        """
        cfg, obj, bc = self.cfg, self.cfg.objective, self.cfg.backbone
        lat = batch[LATENTS]
        dev = lat.device
        B, Fr = lat.shape[:2]
        num_frames = batch.get(NUM_FRAMES, torch.full((B,), Fr)).to(dev)
        episode_frames = batch.get(EPISODE_FRAMES, num_frames).to(dev)
        start = batch.get(START, torch.zeros(B, dtype=torch.long)).to(dev)
        S = min(obj.segments, Fr)
        idx = start[:, None] + torch.arange(S, device=dev)  # (B, S) absolute segments of the window
        in_episode = idx < num_frames[:, None]
        idx = idx.clamp(max=Fr - 1)
        seg_valid = in_episode & (idx >= 1)  # segment 0 predicts nothing anyone uses
        if obj.full_context:  # only segments whose history is the whole window, as at inference (issue 22's ladder)
            pos = torch.arange(S, device=dev)[None]  # (1, S) position in the training window
            seg_valid = seg_valid & ((pos >= bc.window - 1) | (start[:, None] == 0))
        rows = torch.arange(B, device=dev)[:, None]
        z = lat[rows, idx]  # (B, S, V, C, h, w)
        J = bc.actions_per_segment
        blocks, bvalid = action_blocks(self.normalize_actions(batch[ACTIONS].to(dev)), Fr, J, batch.get(ACTION_MASK),
                                       bc.action_horizon)
        a, a_valid = blocks[rows, idx], bvalid.to(dev)[rows, idx] & seg_valid[..., None]  # (B, S, Jh, A), (B, S, Jh)

        def rand(*shape):
            return torch.rand(shape, generator=generator).to(dev)

        def randn(shape):
            return torch.randn(shape, generator=generator).to(dev)

        fl = cfg.flow
        sv = sample_sigma((B, S), fl.shift_video, generator=generator).to(dev)  # one level per frame
        sa = sample_sigma((B, S), fl.shift_action, generator=generator).to(dev)  # one level per action chunk
        ev, ea = randn(z.shape), randn(a.shape)
        if obj.action_regression:  # the chunk regressed: always the pure-noise level, the noise at its mean (0),
            sa, ea = torch.ones_like(sa), torch.zeros_like(ea)  # so the target e - x is -x (an MSE on the actions)
        renoise = rand(B) < obj.noisy_history_p  # noisy-history augmentation, per sample
        cs = sample_sigma((B, S), fl.shift_video, high=fl.history_sigma_max, generator=generator).to(dev)
        cs = torch.where(renoise[:, None], cs, torch.zeros_like(cs))
        clean_video = add_noise(z, randn(z.shape), cs)
        n_clean = S * (bc.tokens_per_frame + J)  # clean (executed) actions: J per segment whatever the horizon
        keep = rand(B, n_clean) >= obj.kv_dropout if obj.kv_dropout > 0 else None
        hide = rand(B, S) < obj.skip_video_prob if obj.skip_video_prob > 0 else None
        no_history = rand(B) < obj.action_history_dropout if obj.action_history_dropout > 0 else None
        text, text_mask = self.encode_instruction(batch[INSTRUCTION], B)

        mem = None
        if self.dhem is not None:  # memory from the episode's first frame, up to the window's last segment
            mem = self.memory_readouts(self.event_features(lat[:, :max(1, int(idx.max()))]), idx)
        video = obj.lambda_video > 0  # else the noisy video tokens are left out: they affect only L_video
        vv, va = self.denoise_window(idx, add_noise(z, ev, sv) if video else None, sv, clean_video, cs,
                                     add_noise(a, ea, sa), sa, a[:, :, :J], text, text_mask, mem, keep, hide, no_history)

        n_seg = seg_valid.sum().clamp_min(1)
        if video:
            l_video = ((vv - velocity_target(z, ev)) ** 2).flatten(2).mean(-1)  # (B, S) per-frame MSE, velocity
            l_video = (l_video * seg_valid).sum() / n_seg
        else:
            l_video = z.new_zeros(())
        # the action head's output is the velocity e - x, or (flow.action_prediction "sample") the clean chunk x
        a_target = a if fl.action_prediction == "sample" else velocity_target(a, ea)
        l_action = ((va - a_target) ** 2).mean(-1) * a_valid  # (B, S, Jh) masked
        has = a_valid.any(-1)  # (B, S)
        l_action = ((l_action.sum(-1) / a_valid.sum(-1).clamp_min(1)) * has).sum() / has.sum().clamp_min(1)
        total = obj.lambda_video * l_video + l_action  # eq:complete_objective (lambda_video = 1 there)
        terms = {"video": l_video, "action": l_action}
        if mem is not None:
            flat = seg_valid.flatten()  # (B S,) rows of mem.state
            l_div = diversity_loss(_rows(mem.state, flat)) if flat.any() else total.new_zeros(())  # eq:diversity_loss
            total = total + obj.lambda_div * l_div
            terms["div"] = l_div
            if mem.progress_logits is not None:  # eq:progress_loss
                y = progress_targets(idx, episode_frames[:, None].expand(B, S), cfg.memory.progress_bins).to(dev)
                logits = mem.progress_logits.flatten(0, 1)  # (B S, P) against bins y (B S,)
                l_prog = progress_loss(logits[flat], y.flatten()[flat]) if flat.any() else total.new_zeros(())
                total = total + obj.lambda_prog * l_prog
                terms["prog"] = l_prog
        terms["total"] = total
        return total, {k: v.detach() for k, v in terms.items()}

    # --- inference

    def stream(self, instruction, batch: int = 1, action_history: bool | None = None) -> "StreamingPolicy":
        """A closed-loop policy for `batch` parallel episodes of one instruction (or B instructions).

        action_history: whether the predictions see the executed actions (False: as the windows that
        action-history dropout hid in training); None = unless the model was trained with them always hidden."""
        if action_history is None:
            action_history = self.cfg.objective.actions_see_history
        from dimwam.stream import StreamingPolicy  # dimwam/stream.py imports this module

        return StreamingPolicy(self, instruction, batch, action_history)
