"""Contract tests for dimwam/wam.py: the objective, truncated backpropagation through memory, the streaming policy
(equal to the teacher-forced training forward), memory kept out of the KV cache, and a tiny overfit. Debug preset."""

import math
from dataclasses import replace

import pytest
import torch

from dimwam.config import ModelConfig, get_preset
from dimwam.memory import MemoryState
from dimwam.wam import (
    ACTION_MASK, ACTIONS, EPISODE_FRAMES, INSTRUCTION, LATENTS, NUM_FRAMES, START, WorldActionModel, action_blocks,
)


pytestmark = pytest.mark.usefixtures("one_thread")


DEBUG = get_preset("debug").model
TEXT = "put the block back where it started"


def _model(cfg: ModelConfig = DEBUG, seed=0) -> WorldActionModel:
    """A debug model pushed away from its adaLN-Zero start, so every output depends on every input."""
    torch.manual_seed(seed)
    m = WorldActionModel(cfg)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return m.eval()


def _latents(B, F, cfg=DEBUG, seed=0):
    c = cfg.backbone
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, F, c.cameras, c.latent_channels, c.latent_size, c.latent_size, generator=g)


def _frame(B, cfg=DEBUG, seed=0):
    return _latents(B, 1, cfg, seed)[:, 0]


# -----------------------------------------------------------------------------
# segments and the objective


def test_action_blocks_pair_each_frame_with_the_actions_leading_to_it():
    J, F = 4, 3
    actions = torch.arange(2 * 12 * 1, dtype=torch.float32).reshape(2, 12, 1)  # action t has value t (row 0)
    blocks, valid = action_blocks(actions, F, J)
    assert blocks.shape == (2, F, J, 1) and valid.shape == (2, F, J)
    assert (blocks[:, 0] == 0).all() and not valid[:, 0].any()  # the cold-start chunk
    assert blocks[0, 1, :, 0].tolist() == [0, 1, 2, 3] and blocks[0, 2, :, 0].tolist() == [4, 5, 6, 7]
    assert valid[:, 1:].all()  # actions 8..11 follow the last frame and are dropped
    short, v = action_blocks(actions[:, :6], F, J)  # too few actions: padding, marked invalid
    assert v[0, 2].tolist() == [True, True, False, False]


def _batch(B=2, F=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {LATENTS: _latents(B, F, seed=seed), ACTIONS: torch.randn(B, 4 * F, 8, generator=g), INSTRUCTION: TEXT}


def test_loss_has_every_term_of_the_complete_objective_and_backpropagates():
    m = WorldActionModel(DEBUG)
    batch = _batch()
    batch[START] = torch.tensor([0, 3])
    total, terms = m.loss(batch, generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"video", "action", "div", "prog", "total"}
    o = DEBUG.objective
    expect = terms["video"] + terms["action"] + o.lambda_div * terms["div"] + o.lambda_prog * terms["prog"]
    assert torch.allclose(total.detach(), expect) and torch.isfinite(total)  # eq:complete_objective
    # adaLN-Zero start: v = 0, so L_video = E|e - x|^2 ~ 1 + E x^2 = 2, and L_prog = log(bins) for a uniform head
    assert 1.5 < terms["video"] < 2.5 and abs(terms["prog"] - math.log(DEBUG.memory.progress_bins)) < 0.7
    total.backward()
    for name in ("backbone.video_out.weight", "backbone.action_out.weight", "dhem.writer.queries",
                 "dhem.progress_head.proj.weight", "event_pos"):
        assert m.get_parameter(name).grad is not None and m.get_parameter(name).grad.abs().sum() > 0, name


def test_loss_respects_padding_and_episode_bounds():
    m = WorldActionModel(DEBUG)
    batch = _batch(F=9)
    batch[NUM_FRAMES] = torch.tensor([9, 5])
    batch[EPISODE_FRAMES] = torch.tensor([30, 5])
    batch[START] = torch.tensor([3, 2])  # row 1's window runs past its last frame: those segments are padding
    batch[ACTION_MASK] = torch.ones(2, 36, dtype=torch.bool)
    total, terms = m.loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(total)
    batch2 = dict(batch)
    batch2[LATENTS] = batch[LATENTS].clone()
    batch2[LATENTS][1, 5:] = 1e3  # frames past row 1's end must not matter
    total2, _ = m.loss(batch2, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(total, total2)


def test_baseline_without_memory_has_only_denoising_terms():
    cfg = get_preset("debug/lingbot-va").model
    m = WorldActionModel(cfg)
    assert m.dhem is None
    total, terms = m.loss(_batch(), generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"video", "action", "total"}
    total.backward()
    noprog = WorldActionModel(get_preset("debug/8x12-noprog").model)
    assert set(noprog.loss(_batch())[1]) == {"video", "action", "div", "total"}


def test_lambda_video_weighs_the_video_term_and_zero_trains_the_actions_alone():
    """The ladder's action-only rung (issue 22): total = lambda_video L_video + L_action; at 0 the noisy video is
    left out (the term reads 0) and no gradient reaches the video head."""
    base = get_preset("debug/lingbot-va").model
    cfg = replace(base, objective=replace(base.objective, lambda_video=0.25))
    total, terms = WorldActionModel(cfg).loss(_batch(), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(total.detach(), 0.25 * terms["video"] + terms["action"])
    m = WorldActionModel(replace(base, objective=replace(base.objective, lambda_video=0.0)))
    total, terms = m.loss(_batch(), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(total.detach(), terms["action"]) and terms["video"] == 0
    total.backward()
    assert m.get_parameter("backbone.video_out.weight").grad is None  # the video head is not even run
    assert m.get_parameter("backbone.action_out.weight").grad.abs().sum() > 0


def test_action_regression_is_deterministic_in_training_and_at_inference():
    """objective.action_regression: the action term no longer depends on the drawn noise (level 1, zero noise:
    an MSE on -x), and `predict` returns the same chunk whatever the generator or noise scale."""
    base = get_preset("debug/lingbot-va").model
    obj = replace(base.objective, action_regression=True, noisy_history_p=0.0, kv_dropout=0.0)
    m = _model(replace(base, objective=obj))
    batch = _batch()
    terms = [m.loss(batch, generator=torch.Generator().manual_seed(s))[1] for s in (0, 1)]
    assert torch.allclose(terms[0]["action"], terms[1]["action"])
    assert not torch.allclose(terms[0]["video"], terms[1]["video"])  # the video is still denoised
    chunks = []
    for seed, scale in ((0, 1.0), (1, 0.5)):
        pol = m.stream(TEXT, batch=1)
        pol.observe(_frame(1))
        chunks.append(pol.predict(generator=torch.Generator().manual_seed(seed), noise_scale=scale, skip_video=True)[1])
    assert torch.equal(chunks[0], chunks[1])
    flow = _model(base)  # the flow model's chunks do depend on the noise
    pols = [flow.stream(TEXT, batch=1) for _ in range(2)]
    for pol in pols:
        pol.observe(_frame(1))
    a, b = (pol.predict(generator=torch.Generator().manual_seed(s), skip_video=True)[1] for pol, s in zip(pols, (0, 1)))
    assert not torch.equal(a, b)


def test_sample_prediction_is_the_negated_velocity_head_under_regression():
    """flow.action_prediction "sample": the action head's output is the clean chunk. Under action regression (level
    1, zero noise) the velocity target is -x, so a sample-predicting model equals a velocity-predicting one whose
    action head is negated: the same action loss, and the same predicted chunk through v = (x_s - x^) / s."""
    base = get_preset("debug/lingbot-va").model
    obj = replace(base.objective, action_regression=True, noisy_history_p=0.0, kv_dropout=0.0)
    vel = replace(base, objective=obj)
    smp = replace(vel, flow=replace(vel.flow, action_prediction="sample"))
    a, b = _model(smp), _model(vel)
    with torch.no_grad():
        for name in ("weight", "bias"):  # away from the adaLN-Zero start, where both heads output 0
            w = a.get_parameter(f"backbone.action_out.{name}")
            w.copy_(torch.randn(w.shape, generator=torch.Generator().manual_seed(1)))
            b.get_parameter(f"backbone.action_out.{name}").copy_(-w)
    batch = _batch()
    la, lb = (m.loss(batch, generator=torch.Generator().manual_seed(0))[1]["action"] for m in (a, b))
    assert torch.allclose(la, lb, rtol=1e-5) and la > 0
    chunks = []
    for m in (a, b):
        pol = m.stream(TEXT, batch=1)
        pol.observe(_frame(1))
        chunks.append(pol.predict(generator=torch.Generator().manual_seed(0), skip_video=True)[1])
    assert torch.allclose(chunks[0], chunks[1], atol=1e-5)
    flow = replace(base, flow=replace(base.flow, action_prediction="sample"))  # with noise the two differ
    lf = _model(flow).loss(batch, generator=torch.Generator().manual_seed(0))[1]["action"]
    assert not torch.allclose(lf, _model(base).loss(batch, generator=torch.Generator().manual_seed(0))[1]["action"])


def test_full_context_loss_drops_segments_whose_history_the_window_start_cut():
    """objective.full_context: in a window starting mid-episode only segments at position >= W - 1 carry loss (their
    actions may change freely elsewhere); a window from frame 0 keeps every segment."""
    base = get_preset("debug/lingbot-va").model  # window W = 4
    # the executed actions hidden but the latest (so that changing a segment's actions changes its target only)
    cfg = replace(base, objective=replace(base.objective, full_context=True, segments=8, action_history_dropout=1.0))
    m, W, J = _model(cfg), cfg.backbone.window, cfg.backbone.actions_per_segment
    batch = _batch(B=1, F=14)

    def loss(b, start):
        return m.loss({**b, START: torch.tensor([start])}, generator=torch.Generator().manual_seed(0))[0]

    changed = {**batch, ACTIONS: batch[ACTIONS].clone()}
    start = 5  # segments 5..12; the first W - 1 = 3 (5, 6, 7) see a cut history: their actions lead from J(k-1)
    changed[ACTIONS][0, J * (start - 1):J * (start + W - 2) - 1] += 5.0  # not segment 7's last: segment 8 sees it
    assert torch.allclose(loss(batch, start), loss(changed, start))
    plain = replace(cfg, objective=replace(cfg.objective, full_context=False))
    m_plain = _model(plain)
    assert not torch.allclose(*(m_plain.loss({**b, START: torch.tensor([start])},
                                             generator=torch.Generator().manual_seed(0))[0] for b in (batch, changed)))
    changed[ACTIONS][0, J * (start + W - 2):J * (start + W - 1)] += 5.0  # segment 8 sees a whole window
    assert not torch.allclose(loss(batch, start), loss(changed, start))
    first = {**batch, ACTIONS: batch[ACTIONS].clone()}
    first[ACTIONS][0, 0:J] += 5.0  # segment 1 of a window from frame 0 carries loss
    assert not torch.allclose(loss(batch, 0), loss(first, 0))


# -----------------------------------------------------------------------------
# four-segment truncated backpropagation through memory


def test_loss_at_segment_i_reaches_the_last_four_memory_writes_only():
    # 8 slots: with <= 7 writes Algorithm 1 never discards or merges, so every write in reach must get gradient
    cfg = replace(DEBUG, memory=replace(DEBUG.memory, slots=8))
    m = _model(cfg)
    F, i = 9, 7
    feats = m.event_features(_latents(1, F, cfg)).detach().requires_grad_(True)  # (1, F, Lv, D)
    read = m.memory_readouts(feats, torch.tensor([[i]]))
    (read.tokens * torch.randn_like(read.tokens)).sum().backward()
    g = feats.grad.abs().flatten(2).sum(-1)[0]  # (F,) gradient reaching each frame's write
    trunc = cfg.objective.truncation
    assert (g[i - trunc:i] > 0).all()  # frames i-4 .. i-1 (the 4 latest real observations)
    assert (g[:i - trunc] == 0).all()  # nothing before: the truncation boundary
    assert (g[i:] == 0).all()  # nor from the future


def test_truncation_holds_for_every_segment_of_a_window():
    m = _model()
    F = 10
    feats = m.event_features(_latents(1, F)).detach().requires_grad_(True)
    segs = torch.arange(1, F)[None]
    read = m.memory_readouts(feats, segs)
    for s, i in enumerate(segs[0].tolist()):
        feats.grad = None
        read.tokens[0, s].sum().backward(retain_graph=True)
        g = feats.grad.abs().flatten(2).sum(-1)[0]
        assert (g[:max(0, i - 4)] == 0).all() and (g[i:] == 0).all(), i
        assert g[max(0, i - 4):i].sum() > 0, i  # (a single write may get none: Algorithm 1 can discard it)


def test_truncated_chain_has_the_values_of_the_full_chain():
    m = _model()
    F = 10
    feats = m.event_features(_latents(2, F))
    read = m.memory_readouts(feats, torch.arange(F)[None].expand(2, F))
    with torch.no_grad():
        state = m.dhem.init_state(2)
        for j in range(F - 1):
            state = m.dhem.write(state, feats[:, j], j)
    last = read.state.tokens.reshape(2, F, *read.state.tokens.shape[1:])[:, -1]
    assert torch.allclose(last, state.tokens, atol=1e-5)
    assert torch.equal(read.state.valid.reshape(2, F, *state.valid.shape[1:])[:, -1], state.valid)


def test_deduplicated_memory_projections_have_the_same_values_and_gradients():
    # training projects each distinct memory event once (MemoryRead.unique/index); an event of the no-gradient
    # chain and the same candidate written with gradient must stay apart, or gradient would cross the truncation
    m = _model()
    B, F = 2, 20  # long enough for Algorithm 1 to discard and merge in the 2 x 4 debug banks
    batch = _batch(B, F)
    batch[START] = torch.tensor([F - 6, 5])
    feats = m.event_features(_latents(B, F)).detach()
    read = m.memory_readouts(feats, torch.arange(6)[None] + torch.tensor([[F - 6], [5]]))
    assert torch.equal(read.unique[read.index], read.tokens * read.mask[..., None])
    assert read.unique.shape[0] < read.index.numel() // 2  # it does de-duplicate
    grads, losses = [], []
    for dedupe in (True, False):
        m.dedupe_memory = dedupe
        m.zero_grad()
        total, _ = m.loss(batch, generator=torch.Generator().manual_seed(0))
        total.backward()
        losses.append(total.detach())
        grads.append({n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None})
    assert torch.allclose(losses[0], losses[1], rtol=1e-5)
    assert grads[0].keys() == grads[1].keys() and "dhem.writer.queries" in grads[0]
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], rtol=1e-4, atol=1e-6), n


# -----------------------------------------------------------------------------
# streaming == teacher-forced training forward


def _teacher_forced(m, Z, blocks, noise_v, noise_a, hide_video=None, hide_actions=None):
    """The training forward at sigma = 1 on given latents/actions/noise -> one-step predictions (latents, actions)."""
    B, F = Z.shape[:2]
    frame = torch.arange(F)[None].expand(B, F)
    ones, zeros = torch.ones(B, F), torch.zeros(B, F)
    text, tmask = m.encode_instruction(TEXT, B)
    with torch.no_grad():
        mem = m.memory_readouts(m.event_features(Z), frame) if m.dhem is not None else None
        vv, va = m.denoise_window(frame, noise_v, ones, Z, zeros, noise_a, ones, blocks, text, tmask, mem,
                                  hide_video=hide_video, hide_actions=hide_actions)
    return noise_v - vv, m.denormalize_actions(noise_a - va), mem  # x = e - v(e, 1): one Euler step from s = 1


@pytest.mark.parametrize("variant", ["debug", "debug/lingbot-va"])
def test_streaming_predictions_equal_the_training_forward(variant):
    cfg = get_preset(variant).model
    m = _model(cfg)
    m.set_action_stats(torch.linspace(-2, 0, 8), torch.linspace(1, 3, 8))  # a non-trivial normalisation
    B, F = 2, 8  # F > window (4): the cache slides
    assert F > cfg.backbone.window
    g = torch.Generator().manual_seed(1)
    executed = torch.randn(F, B, 4, 8, generator=torch.Generator().manual_seed(2))
    policy = m.stream(TEXT, batch=B)
    policy.observe(_frame(B, cfg))
    Z, NV, NA, A, extras = [_frame(B, cfg)], [torch.zeros_like(_frame(B, cfg))], [torch.zeros(B, 4, 8)], [], []
    for i in range(1, F):
        z, a, ex = policy.predict(steps_video=1, steps_action=1, generator=g)
        Z.append(z), NV.append(ex["noise_video"]), NA.append(ex["noise_action"]), A.append(a), extras.append(ex)
        policy.observe(z, executed[i])  # observe the imagined frame, so the training forward can see the same inputs
    Z, NV, NA = torch.stack(Z, 1), torch.stack(NV, 1), torch.stack(NA, 1)
    blocks = torch.cat([torch.zeros(B, 1, 4, 8), m.normalize_actions(executed[1:].transpose(0, 1))], 1)
    pz, pa, mem = _teacher_forced(m, Z, blocks, NV, NA)
    assert torch.allclose(pz[:, 1:], Z[:, 1:], atol=1e-4), (pz[:, 1:] - Z[:, 1:]).abs().max()
    assert torch.allclose(pa[:, 1:], torch.stack(A, 1), atol=1e-4), (pa[:, 1:] - torch.stack(A, 1)).abs().max()
    assert (Z[:, 1:] - NV[:, 1:]).abs().mean() > 1e-2  # the velocity is not trivially zero
    if mem is not None:  # the memory the policy conditioned on at its last decision is M_{F-1} of training
        last = mem.state.tokens.reshape(B, F, *mem.state.tokens.shape[1:])[:, -1]
        assert torch.allclose(extras[-1]["memory"].tokens, last, atol=1e-5)
        p = extras[-1]["progress"]
        assert p.shape == (B, cfg.memory.progress_bins) and torch.allclose(p.sum(-1), torch.ones(B))


def test_skip_video_equals_training_with_the_video_hidden_from_actions():
    m = _model()
    B, F = 2, 6
    real = _latents(B, F, seed=3)
    executed = torch.randn(F, B, 4, 8, generator=torch.Generator().manual_seed(2))
    g = torch.Generator().manual_seed(1)
    policy = m.stream(TEXT, batch=B)
    policy.observe(real[:, 0])
    NA, A = [torch.zeros(B, 4, 8)], []
    for i in range(1, F):
        z, a, ex = policy.predict(steps_action=1, skip_video=True, generator=g)
        assert z is None and policy.pred is None
        NA.append(ex["noise_action"]), A.append(a)
        policy.observe(real[:, i], executed[i])
    blocks = torch.cat([torch.zeros(B, 1, 4, 8), m.normalize_actions(executed[1:].transpose(0, 1))], 1)
    _, pa, _ = _teacher_forced(m, real, blocks, torch.zeros_like(real), torch.stack(NA, 1),
                               hide_video=torch.ones(B, F, dtype=torch.bool))
    assert torch.allclose(pa[:, 1:], torch.stack(A, 1), atol=1e-4)
    # by default a stream imagines the frame, unless the model's actions never saw one in training
    policy = m.stream(TEXT, batch=B)
    policy.observe(real[:, 0])
    assert policy.predict(steps_video=1, steps_action=1)[0] is not None
    m.cfg = replace(m.cfg, objective=replace(m.cfg.objective, skip_video_prob=1.0))
    policy = m.stream(TEXT, batch=B)
    policy.observe(real[:, 0])
    assert policy.predict(steps_video=1, steps_action=1)[0] is None


def _histories(shape, seed=2, keep=1):
    """Executed-action chunks (..., J, A): a base, one that differs in all but each chunk's `keep` latest actions,
    and one that differs in the earliest of those `keep` only (the latest action for keep = 1)."""
    base = torch.randn(shape, generator=torch.Generator().manual_seed(seed))
    other = torch.randn(shape, generator=torch.Generator().manual_seed(seed + 1))
    earlier, last = other.clone(), base.clone()
    earlier[..., -keep:, :] = base[..., -keep:, :]
    last[..., -keep, :] = other[..., -keep, :]
    return {"base": base, "earlier": earlier, "last": last}


@pytest.mark.parametrize("keep", [1, 2])
def test_stream_without_action_history_equals_training_with_the_history_hidden(keep):
    """stream(action_history=False) is the training forward under action-history dropout; its predictions depend on
    the `keep` latest executed actions only (objective.history_actions), while those of a stream with history
    depend on the earlier ones too."""
    m = _model()
    m.cfg = replace(m.cfg, objective=replace(m.cfg.objective, history_actions=keep))
    B, F = 2, 6
    real = _latents(B, F, seed=3)
    runs = {}
    for history in (False, True):
        for name, executed in _histories((F, B, 4, 8), keep=keep).items():
            g = torch.Generator().manual_seed(1)
            policy = m.stream(TEXT, batch=B, action_history=history)
            policy.observe(real[:, 0])
            NV, NA, Z, A = [torch.zeros_like(real[:, 0])], [torch.zeros(B, 4, 8)], [real[:, 0]], []
            for i in range(1, F):
                z, a, ex = policy.predict(steps_video=1, steps_action=1, generator=g)
                NV.append(ex["noise_video"]), NA.append(ex["noise_action"]), Z.append(z), A.append(a)
                policy.observe(z, executed[i])
            runs[history, name] = torch.stack(A, 1)
            if not history:
                blocks = torch.cat([torch.zeros(B, 1, 4, 8), m.normalize_actions(executed[1:].transpose(0, 1))], 1)
                pz, pa, _ = _teacher_forced(m, torch.stack(Z, 1), blocks, torch.stack(NV, 1), torch.stack(NA, 1),
                                            hide_actions=torch.ones(B, dtype=torch.bool))
                assert torch.allclose(pa[:, 1:], runs[history, name], atol=1e-4)
                assert torch.allclose(pz[:, 1:], torch.stack(Z, 1)[:, 1:], atol=1e-4)
    assert torch.allclose(runs[False, "base"], runs[False, "earlier"], atol=1e-5)  # only the `keep` latest actions are seen
    assert not torch.allclose(runs[False, "base"], runs[False, "last"], atol=1e-3)
    assert not torch.allclose(runs[True, "base"], runs[True, "earlier"], atol=1e-3)
    assert m.stream(TEXT).action_history  # default: with history, unless trained with it always hidden
    m.cfg = replace(m.cfg, objective=replace(m.cfg.objective, action_history_dropout=1.0))
    assert not m.stream(TEXT).action_history


def test_action_history_dropout_hides_the_executed_actions_in_training():
    """loss() passes a per-window draw of action_history_dropout to denoise_window, where the hidden rows' outputs
    depend on the latest executed action before each segment only, and the other rows' on all of them."""
    m = _model()
    B, F = 8, 6
    seen = []
    real = m.denoise_window
    m.denoise_window = lambda *a, **k: seen.append(a[13]) or real(*a, **k)
    for p in (1.0, 0.5, 0.0):
        m.cfg = replace(m.cfg, objective=replace(m.cfg.objective, action_history_dropout=p))
        m.loss(_batch(B, F), generator=torch.Generator().manual_seed(0))
    assert seen[0].all() and 0 < seen[1].sum() < B and seen[2] is None
    m.denoise_window = real
    frame = torch.arange(F)[None].expand(2, F)
    z = _latents(2, F)
    text, tmask = m.encode_instruction(TEXT, 2)
    noise_a = torch.randn(2, F, 4, 8)
    outs = {}
    for name, clean_a in _histories((2, F, 4, 8)).items():
        with torch.no_grad():
            outs[name] = m.denoise_window(frame, z, torch.ones(2, F), z, torch.zeros(2, F), noise_a,
                                          torch.ones(2, F), clean_a, text, tmask, hide_actions=torch.tensor([True, False]))
    for k in (0, 1):  # video, actions
        assert torch.allclose(outs["base"][k][0], outs["earlier"][k][0], atol=1e-5)  # hidden row
        assert not torch.allclose(outs["base"][k][0], outs["last"][k][0], atol=1e-3)
    assert not torch.allclose(outs["base"][1][1], outs["earlier"][1][1], atol=1e-3)  # row with history


def test_noise_scale_scales_the_initial_noise_and_zero_is_deterministic():
    """predict(noise_scale=s) integrates from s times the same draws; s = 0 gives one chunk whatever the seed."""
    m = _model()
    B = 2
    frame = _frame(B, seed=4)
    out = {}
    for scale, seed in ((1.0, 0), (0.5, 0), (0.0, 0), (0.0, 7)):
        p = m.stream(TEXT, batch=B)
        p.observe(frame)
        out[scale, seed] = p.predict(generator=torch.Generator().manual_seed(seed), noise_scale=scale)
    assert torch.equal(out[0.5, 0][2]["noise_action"], 0.5 * out[1.0, 0][2]["noise_action"])
    assert torch.equal(out[0.0, 0][1], out[0.0, 7][1]) and torch.equal(out[0.0, 0][0], out[0.0, 7][0])
    assert not torch.allclose(out[1.0, 0][1], out[0.5, 0][1])
    p = m.stream(TEXT, batch=B)
    p.observe(frame)
    with pytest.raises(ValueError, match="noise_scale"):
        p.predict(noise_scale=-1.0)


def test_memory_tokens_never_enter_the_kv_cache():
    m = _model()
    c = DEBUG.backbone
    B = 2
    pa, pb = m.stream(TEXT, batch=B), m.stream(TEXT, batch=B)
    preds = []
    for i in range(6):
        acts = None if i == 0 else torch.randn(B, 4, 8, generator=torch.Generator().manual_seed(i))
        for p in (pa, pb):
            p.observe(_frame(B, seed=10 + i), acts)
        # scramble b's memory: the cache must not notice, the noisy tokens must
        pb.memory = MemoryState(pb.memory.tokens + torch.randn_like(pb.memory.tokens), pb.memory.time,
                                pb.memory.mass, pb.memory.valid)
        preds.append([p.predict(generator=torch.Generator().manual_seed(0)) for p in (pa, pb)])
    for ea, eb in zip(pa.cache, pb.cache):
        assert ea.segment.numel() == c.tokens_per_frame + c.actions_per_segment  # one segment's clean tokens only
        for (ka, va), (kb, vb) in zip(ea.kv, eb.kv):
            assert ka.shape[2] == c.tokens_per_frame + c.actions_per_segment
            assert torch.equal(ka, kb) and torch.equal(va, vb)
    assert pa.pred.segment.numel() == c.tokens_per_frame  # the imagined frame: video tokens only
    assert len(pa.cache) == c.window - 1  # sliding window of real segments
    (za, aa, _), (zb, ab, _) = preds[-1]
    assert not torch.allclose(za, zb) and not torch.allclose(aa, ab)  # memory does condition the prediction


def _masked_window(m, seed, B=2, F=8):
    """Positional arguments of one `denoise_window` call with memory and the training-time mask edits clean-KV
    dropout and hidden video: (frame, noisy video, its levels, clean video, its levels, noisy actions, their
    levels, clean actions, text, text mask, memory, keep, hide)."""
    Z = _latents(B, F)
    g = torch.Generator().manual_seed(seed)
    frame = torch.arange(F)[None].expand(B, F) + torch.tensor([[0], [3]])
    a = torch.randn(B, F, 4, 8, generator=g)
    sv, sa, cs = torch.rand(B, F, generator=g), torch.rand(B, F, generator=g), torch.rand(B, F, generator=g)
    text, tmask = m.encode_instruction(TEXT, B)
    mem = m.memory_readouts(m.event_features(_latents(B, F + 3, seed=1)), frame)
    c = DEBUG.backbone
    keep = torch.rand(B, F * (c.tokens_per_frame + c.actions_per_segment), generator=g) > 0.3
    hide = torch.rand(B, F, generator=g) > 0.5
    return (frame, torch.randn_like(Z), sv, Z, cs, torch.randn_like(a), sa, a, text, tmask, mem, keep, hide)


def test_partitioned_attention_equals_the_dense_mask():
    # the training fast path (backbone.partition) must be an exact re-partition of the dense block mask,
    # with every training-time mask edit: clean-KV dropout and hidden video
    m = _model()
    args = _masked_window(m, 5)
    with torch.no_grad():
        fast, ref = m.denoise_window(*args), m.denoise_window(*args, dense=True)
    for x, y in zip(fast, ref):
        assert torch.allclose(x, y, atol=1e-5), (x - y).abs().max()


def test_the_actions_do_not_depend_on_the_noisy_video_tokens():
    """Without noisy video (noisy_video=None, what `loss` does at lambda_video = 0) the action predictions are the
    same, with every training-time mask edit on (clean-KV dropout, hidden video, action-history dropout), and a
    lambda_video = 0 loss equals the action term of the full model's loss on the same draws."""
    m = _model()
    args = _masked_window(m, 6) + (torch.tensor([True, False]),)  # with action-history dropout in row 0
    with torch.no_grad():
        vv, va = m.denoise_window(*args)
        none, va0 = m.denoise_window(args[0], None, *args[2:])
    assert vv is not None and none is None
    assert torch.allclose(va, va0, atol=1e-5), (va - va0).abs().max()
    batch = _batch(2, 10)
    no_video = WorldActionModel(replace(DEBUG, objective=replace(DEBUG.objective, lambda_video=0.0)))
    no_video.load_state_dict(m.state_dict())
    with torch.no_grad():
        _, full = m.loss(batch, torch.Generator().manual_seed(1))
        total, terms = no_video.loss(batch, torch.Generator().manual_seed(1))
    assert terms["video"] == 0 and torch.allclose(terms["action"], full["action"], atol=1e-6)


def test_stream_checks_its_inputs():
    m = WorldActionModel(DEBUG)
    p = m.stream(TEXT, batch=2)
    with pytest.raises(ValueError, match="observe"):
        p.predict()
    with pytest.raises(ValueError, match="first observation"):
        p.observe(_frame(2), torch.zeros(2, 4, 8))
    with pytest.raises(ValueError, match="latent_frame"):
        p.observe(_frame(1))
    p.observe(_frame(2))
    with pytest.raises(ValueError, match="needs the 4 actions"):
        p.observe(_frame(2))
    z, a, ex = p.predict()
    assert z.shape == _frame(2).shape and a.shape == (2, 4, 8) and ex["segment"] == 1


def test_action_normalisation_roundtrip_and_constant_dims():
    m = WorldActionModel(DEBUG)
    low, high = torch.linspace(-3, 0, 8), torch.linspace(1, 4, 8)
    high[7] = low[7]  # a constant dimension
    m.set_action_stats(low, high)
    a = torch.randn(5, 8)
    assert torch.allclose(m.denormalize_actions(m.normalize_actions(a)), a, atol=1e-5)
    assert torch.allclose(m.normalize_actions(low)[:7], -torch.ones(7))
    assert torch.allclose(m.normalize_actions(high)[:7], torch.ones(7))


# -----------------------------------------------------------------------------
# a tiny overfit


def _synthetic(B=2, F=10, seed=0):
    """Episodes whose frames drift smoothly (predictable from history) and whose actions follow the frames."""
    c = DEBUG.backbone
    g = torch.Generator().manual_seed(seed)
    phase = torch.rand(B, 1, c.cameras, c.latent_channels, c.latent_size, c.latent_size, generator=g) * 6.28
    k = torch.arange(F).float().reshape(1, F, 1, 1, 1, 1)
    lat = torch.sin(phase + 0.3 * k)
    t = torch.arange(4 * F).float()[None, :, None]
    act = torch.sin(0.05 * t + torch.arange(8).float() + torch.arange(B).float()[:, None, None])
    return {LATENTS: lat, ACTIONS: act, INSTRUCTION: TEXT}


def test_tiny_overfit():
    torch.manual_seed(0)
    m = WorldActionModel(DEBUG)
    batch = _synthetic()
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    hist = []
    for _ in range(150):
        total, terms = m.loss(batch, generator=g)
        opt.zero_grad()
        total.backward()
        opt.step()
        hist.append({k: v.item() for k, v in terms.items()})
    first = {k: sum(h[k] for h in hist[:10]) / 10 for k in hist[0]}
    last = {k: sum(h[k] for h in hist[-10:]) / 10 for k in hist[0]}
    # measured: total 2.7 -> 0.5, video 2.0 -> 0.36, action 1.2 -> 0.15, progress 1.0 -> 0.34
    assert last["total"] < first["total"] / 4, (first, last)
    assert last["video"] < first["video"] / 3, (first, last)
    assert last["action"] < first["action"] / 5, (first, last)
    assert last["prog"] < first["prog"] / 2, (first, last)


def test_override_sets_nested_fields_with_their_types_and_checks():
    from dimwam.config import PresetError, override

    p = override(get_preset("default"), ["model.backbone.patch=2", "train.lr=1", "model.objective.skip_video_prob=0.5",
                                         "data.cameras=[\"head\"]"])
    # the backbone's camera count follows data.cameras (DERIVED), and its latent shape the encoder's
    assert p.model.backbone.patch == 2 and p.model.backbone.tokens_per_frame == 16  # 1 camera x (8 / 2)^2
    q = override(get_preset("default"), ["data.image_size=32", "encoder.latent_channels=4"])
    assert (q.encoder.image_size, q.model.backbone.latent_size, q.model.backbone.latent_channels) == (32, 4, 4)
    assert p.train.lr == 1.0 and isinstance(p.train.lr, float) and p.data.cameras == ("head",)
    assert p.model.objective.skip_video_prob == 0.5
    assert override(get_preset("default"), []) == get_preset("default")
    for bad, needle in [("model.backbone.pach=2", "did you mean 'patch'"), ("train.lr=fast", "expected a float"),
                        ("train.steps=0", "steps must be >= 1"), ("model=1", "whole config"), ("oops", "PATH=VALUE"),
                        ("model.backbone.cameras=1", "follows data.cameras"),  # derived, not set on its own
                        ("variant=\"4x8\"", "follows model.memory"),
                        ("data.image_size=36", "must be divisible"),  # the encoder's check, on the derived size
                        ("model.progress_head=1", "expected a bool"),
                        ("model.objective.action_history_dropout=1.5", "must be in"),
                        ("model.objective.history_actions=0", "history_actions must be >= 1"),
                        ("model.objective.history_actions=5", "must be <= backbone.actions_per_segment")]:
        with pytest.raises(PresetError, match=needle.replace("(", r"\(")):
            override(get_preset("default"), [bad])
    with pytest.raises(PresetError, match="no memory"):
        override(get_preset("default/lingbot-va"), ["model.memory.banks=4"])


def test_the_variant_is_derived_from_the_memory_and_the_progress_head():
    from dimwam.config import VARIANTS, with_memory, with_model

    d = get_preset("default")
    assert d.variant == "8x12" and with_model(d, "bc").variant == "bc" and get_preset("debug").variant is None
    for name, (shape, prog) in VARIANTS.items():
        assert get_preset(f"default/{name}").variant == name == with_memory(d, shape, prog).variant


# -----------------------------------------------------------------------------
# training augmentations of the objective: clean-KV dropout and noisy history (issue 24)


def _window_args(m, B=2, F=6, seed=7):
    """Arguments of one `denoise_window` call over F segments (by name), with memory, at random noise levels."""
    g = torch.Generator().manual_seed(seed)
    frame = torch.arange(F)[None].expand(B, F) + torch.arange(B)[:, None]
    return dict(frame=frame, noisy_video=torch.randn(B, F, *_latents(1, 1).shape[2:], generator=g),
                sigma_video=torch.rand(B, F, generator=g), clean_video=_latents(B, F, seed=seed),
                clean_sigma=torch.zeros(B, F), noisy_action=torch.randn(B, F, 4, 8, generator=g),
                sigma_action=torch.rand(B, F, generator=g), clean_action=torch.randn(B, F, 4, 8, generator=g),
                **dict(zip(("text", "text_mask"), m.encode_instruction(TEXT, B))),
                memory=m.memory_readouts(m.event_features(_latents(B, F + B, seed=1)), frame))


def _segment_keep(B, F, drop_video, drop_action, base=None):
    """clean_keep (B, F Lv + F J) over [clean video | clean action], segment-major, with the clean video/action
    tokens of segments drop_video[b] / drop_action[b] (lists of segments per row) set False."""
    c = DEBUG.backbone
    Lv, J, nv = c.tokens_per_frame, c.actions_per_segment, F * c.tokens_per_frame
    keep = torch.ones(B, F * (Lv + J), dtype=torch.bool) if base is None else base.clone()
    for b in range(B):
        for k in drop_video[b]:
            keep[b, k * Lv:(k + 1) * Lv] = False
        for k in drop_action[b]:
            keep[b, nv + k * J:nv + (k + 1) * J] = False
    return keep


def _outputs(m, args, **edit):
    """(video, actions) of denoise_window on args with `edit` applied, by the fast path and the dense reference,
    which must agree."""
    kw = {**args, **edit}
    with torch.no_grad():
        fast, ref = m.denoise_window(**kw), m.denoise_window(**kw, dense=True)
    for x, y in zip(fast, ref):
        assert torch.allclose(x, y, atol=1e-5), (x - y).abs().max()
    return fast


def _changed(x, y, atol=1e-4):
    return not torch.allclose(x, y, atol=atol)


def test_clean_kv_dropout_hides_a_dropped_segment_from_every_later_segment():
    """Clean-KV dropout (objective.kv_dropout): with all clean tokens of segment k dropped (row 0, on top of random
    drops elsewhere), perturbing segment k's clean video changes segment k's own noisy actions (they still see
    their clean video) but no later segment's prediction, and perturbing its clean actions changes nothing at all;
    with nothing dropped (row 1) both perturbations reach the later segments. The fast partitioned path and the
    dense mask agree throughout; a keep mask of all False leaves every query a key (finite outputs)."""
    m = _model()
    B, F, k = 2, 6, 2
    args = _window_args(m, B, F)
    c = DEBUG.backbone
    random = torch.rand(B, F * (c.tokens_per_frame + c.actions_per_segment),
                        generator=torch.Generator().manual_seed(3)) >= 0.3
    random[1] = True  # row 1: nothing dropped
    keep = _segment_keep(B, F, [[k], []], [[k], []], base=random)
    base = _outputs(m, args, clean_keep=keep)
    pv = args["clean_video"].clone()
    pv[:, k] += torch.randn_like(pv[:, k])
    pa = args["clean_action"].clone()
    pa[:, k] += torch.randn_like(pa[:, k])
    video_k = _outputs(m, args, clean_keep=keep, clean_video=pv)
    action_k = _outputs(m, args, clean_keep=keep, clean_action=pa)
    (bv, ba), (vv, va), (av, aa) = base, video_k, action_k
    # row 0, segment k dropped: its clean video reaches its own noisy actions only, its clean actions nothing
    assert torch.allclose(vv[0], bv[0], atol=1e-6)  # noisy video of k sees clean blocks < 2k; later: dropped
    assert torch.allclose(va[0, :k], ba[0, :k], atol=1e-6) and torch.allclose(va[0, k + 1:], ba[0, k + 1:], atol=1e-6)
    assert _changed(va[0, k], ba[0, k])  # visible inside its own segment
    assert torch.allclose(av[0], bv[0], atol=1e-6) and torch.allclose(aa[0], ba[0], atol=1e-6)
    # row 1, nothing dropped: every later segment sees them (directly within the window, then through the chain)
    for s in range(k + 1, F):
        assert _changed(vv[1, s], bv[1, s]) and _changed(va[1, s], ba[1, s]), s
        assert _changed(av[1, s], bv[1, s]) and _changed(aa[1, s], ba[1, s]), s
    assert _changed(va[1, k], ba[1, k]) and torch.allclose(aa[1, :k + 1], ba[1, :k + 1], atol=1e-6)
    # every clean token dropped: each still sees itself, so no query is left without keys
    none = _outputs(m, args, clean_keep=torch.zeros_like(keep))
    assert all(torch.isfinite(x).all() for x in none)


def test_clean_kv_dropout_keep_mask_is_clean_video_then_clean_action_tokens():
    """The keep mask's layout, [clean video (S Lv) | clean action (S J)], each segment-major: dropping only
    segment k's clean-action slots (row 0) makes its clean actions invisible to later segments while its clean
    video stays visible; dropping only its clean-video slots (row 1) hides its clean video tokens but not the
    segment's clean action tokens, which saw that video inside their own segment and carry it on to the later
    segments (the dropout hides a key, not the information a kept token of the same segment took from it)."""
    m = _model()
    B, F, k = 2, 6, 2
    args = _window_args(m, B, F)
    keep = _segment_keep(B, F, [[], [k]], [[k], []])
    base = _outputs(m, args, clean_keep=keep)
    pv = args["clean_video"].clone()
    pv[:, k] += torch.randn_like(pv[:, k])
    pa = args["clean_action"].clone()
    pa[:, k] += torch.randn_like(pa[:, k])
    (bv, ba), (vv, va), (av, aa) = base, _outputs(m, args, clean_keep=keep, clean_video=pv), \
        _outputs(m, args, clean_keep=keep, clean_action=pa)
    assert torch.allclose(av[0], bv[0], atol=1e-6) and torch.allclose(aa[0], ba[0], atol=1e-6)  # actions hidden
    assert _changed(vv[0, k + 1], bv[0, k + 1]) and _changed(va[0, k + 1], ba[0, k + 1])  # video seen
    assert _changed(av[1, k + 1], bv[1, k + 1]) and _changed(aa[1, k + 1], ba[1, k + 1])  # actions seen
    assert _changed(va[1, k], ba[1, k])  # own segment
    # the only path left from segment k's clean video to segment k+1 in row 1 runs through its clean actions:
    # drop those too and it is gone
    both = _segment_keep(B, F, [[], [k]], [[k], [k]])
    b2, v2 = _outputs(m, args, clean_keep=both), _outputs(m, args, clean_keep=both, clean_video=pv)
    assert torch.allclose(v2[0][1, k + 1:], b2[0][1, k + 1:], atol=1e-6)
    assert torch.allclose(v2[1][1, k + 1:], b2[1][1, k + 1:], atol=1e-6)


def _spy_denoise_window(m, sink):
    """Replace m.denoise_window by a stub that records its arguments by name and returns zero predictions (the
    draws of `loss` come before the forward, so they are the same; the stub only saves the transformer pass)."""
    import inspect

    sig = inspect.signature(m.denoise_window)

    def spy(*a, **kw):
        bound = sig.bind(*a, **kw)
        bound.apply_defaults()
        sink.append(dict(bound.arguments))
        nv, na = bound.arguments["noisy_video"], bound.arguments["noisy_action"]
        return (None if nv is None else torch.zeros_like(nv)), torch.zeros_like(na)

    m.denoise_window = spy


def _objective(**kw):
    return replace(DEBUG, objective=replace(DEBUG.objective, **kw))


def test_loss_draws_clean_kv_dropout_per_token_at_the_configured_rate():
    """`loss` passes denoise_window a keep mask over the window's S (Lv + J) clean tokens, drawn from the given
    generator independently per token at rate kv_dropout (0.3, Sec. IV): the dropped fraction of the video and of
    the action slots is each within 4 standard errors of 0.3, rows differ, the tokens of a frame are not dropped
    together, the same seed gives the same mask, and
    kv_dropout = 0 passes None (no dropout)."""
    c = DEBUG.backbone
    p, B, S = DEBUG.objective.kv_dropout, 32, DEBUG.objective.segments
    assert p == 0.3
    seen = []
    m = WorldActionModel(DEBUG)
    _spy_denoise_window(m, seen)
    batch = _batch(B, 9)
    for seed in (0, 1, 0):
        m.loss(batch, generator=torch.Generator().manual_seed(seed))
    keeps = [s["clean_keep"] for s in seen]
    nv = S * c.tokens_per_frame
    n_clean = S * (c.tokens_per_frame + c.actions_per_segment)
    assert all(k.dtype == torch.bool and k.shape == (B, n_clean) for k in keeps)
    assert torch.equal(keeps[0], keeps[2]) and not torch.equal(keeps[0], keeps[1])
    drop = ~torch.cat(keeps[:2])  # two independent draws
    for part in (drop[:, :nv], drop[:, nv:]):
        se = math.sqrt(p * (1 - p) / part.numel())
        assert abs(part.float().mean() - p) < 4 * se, (part.float().mean(), se)
    assert not (drop == drop[:1]).all(-1)[1:].any()  # not one mask for every row
    frames = drop[:, :nv].unflatten(1, (S, c.tokens_per_frame))  # per token, not per frame: P(all Lv equal) ~ 0.06
    assert ((frames == frames[..., :1]).all(-1)).float().mean() < 0.2
    m0 = WorldActionModel(_objective(kv_dropout=0.0))
    seen.clear()
    _spy_denoise_window(m0, seen)
    m0.loss(batch, generator=torch.Generator().manual_seed(0))
    assert seen[0]["clean_keep"] is None


def _expand_like(sigma, x):
    """sigma (B, S) -> (B, S, 1, ..., 1) against x (B, S, ...)."""
    return sigma.reshape(sigma.shape + (1,) * (x.dim() - sigma.dim()))  # (B, S, 1, ..)


def _inverse_shift(s, k):
    """u with shift_sigma(u, k) = s."""
    return s / (k - (k - 1) * s)


def test_noisy_history_renoises_the_clean_video_of_chosen_rows_at_per_frame_levels():
    """Noisy-history augmentation: in the rows `loss` picks, every frame of the window's clean video is re-noised,
    x = add_noise(z, e, s) with fresh Gaussian noise e (not the noisy video's) and a level s per frame drawn as
    documented in dimwam/flow.py, u ~ U[0, flow.history_sigma_max) then shifted by flow.shift_video, so
    0 < s < shift_sigma(history_sigma_max); that same s is the clean tokens' adaLN level (clean_sigma). In the
    other rows clean_sigma is 0 and the clean video is the real latents."""
    from dimwam.flow import shift_sigma

    fl = DEBUG.flow
    B, F = 32, 9
    m = WorldActionModel(DEBUG)
    seen = []
    _spy_denoise_window(m, seen)
    batch = _batch(B, F)
    batch[START] = torch.randint(0, F - DEBUG.objective.segments + 1, (B,), generator=torch.Generator().manual_seed(1))
    for seed in range(3):
        m.loss(batch, generator=torch.Generator().manual_seed(seed))
    us, es = [], []
    for s in seen:
        rows = torch.arange(B)[:, None]
        z = batch[LATENTS][rows, s["frame"]]  # (B, S, ...) the real latents of the window
        cs, cv = s["clean_sigma"], s["clean_video"]
        renoised = (cs > 0).any(-1)
        assert 0 < renoised.sum() < B
        assert (cs[renoised] > 0).all() and (cs[~renoised] == 0).all()  # a whole row or none of it
        assert (cs < shift_sigma(fl.history_sigma_max, fl.shift_video)).all()
        assert torch.equal(cv[~renoised], z[~renoised])
        assert (cv[renoised] != z[renoised]).flatten(2).all(-1).all()  # every frame of a chosen row re-noised
        x = _expand_like(cs, z)
        e = ((cv - (1 - x) * z) / x)[renoised]  # the noise, if cv = add_noise(z, e, cs)
        xv = _expand_like(s["sigma_video"], z)
        ev = (s["noisy_video"] - (1 - xv) * z) / xv  # the noisy video's noise
        assert not torch.allclose(e, ev[renoised], atol=1e-3)  # a draw of its own
        es.append(e.flatten())
        us.append(_inverse_shift(cs[renoised], fl.shift_video))
        assert (cs[renoised].std(-1) > 0).all()  # one level per frame, not per row
    e, u = torch.cat(es), torch.cat(us)
    assert abs(e.mean()) < 0.05 and abs(e.std() - 1) < 0.05  # standard Gaussian noise
    h = fl.history_sigma_max  # u ~ U[0, h): mean h / 2, standard deviation h / sqrt(12)
    assert abs(u.mean() - h / 2) < 4 * h / math.sqrt(12 * u.numel()) and u.max() > 0.95 * h and u.min() < 0.05 * h


def test_noisy_history_picks_rows_with_probability_p():
    """objective.noisy_history_p is a per-sample probability: over 4 x 64 rows the re-noised fraction is within 4
    standard errors of p = 0.5; p = 0 leaves every clean video real (clean_sigma 0) and p = 1 re-noises every row."""
    B = 64
    batch = _batch(B, 7)
    frac = {}
    for p in (0.0, 0.5, 1.0):
        m = WorldActionModel(_objective(noisy_history_p=p))
        seen = []
        _spy_denoise_window(m, seen)
        for seed in range(4 if p == 0.5 else 1):
            m.loss(batch, generator=torch.Generator().manual_seed(seed))
        cs = torch.cat([s["clean_sigma"] for s in seen])
        frac[p] = (cs > 0).all(-1).float().mean()
        if p == 0.0:
            assert (cs == 0).all() and all(torch.equal(s["clean_video"], batch[LATENTS][:, :6]) for s in seen)
    assert frac[0.0] == 0 and frac[1.0] == 1
    assert abs(frac[0.5] - 0.5) < 4 * math.sqrt(0.25 / (4 * B)), frac[0.5]


def test_the_history_noise_level_conditions_the_clean_tokens():
    """clean_sigma reaches the model through the clean video tokens' adaLN: raising it at segment k alone changes
    the predictions that see segment k's clean video (its own noisy actions and every later segment) and none
    that do not (earlier segments, and segment k's noisy video, which sees clean blocks before its own only)."""
    m = _model()
    B, F, k = 2, 6, 2
    args = _window_args(m, B, F)
    cs = torch.zeros(B, F)
    cs[:, k] = 0.4
    (bv, ba), (cv, ca) = _outputs(m, args), _outputs(m, args, clean_sigma=cs)
    assert torch.allclose(cv[:, :k + 1], bv[:, :k + 1], atol=1e-6) and torch.allclose(ca[:, :k], ba[:, :k], atol=1e-6)
    for s in range(k, F):
        assert _changed(ca[:, s], ba[:, s]), s
        if s > k:
            assert _changed(cv[:, s], bv[:, s]), s


# -----------------------------------------------------------------------------
# action horizon: noisy chunks of H segments' actions, E of them executed per decision (dimwam/wam.py)

H, E = 4, 2


def _horizon(cfg: ModelConfig = DEBUG, horizon: int = H, execute: int = E, per_token: int = 1) -> ModelConfig:
    return replace(cfg, backbone=replace(cfg.backbone, action_horizon=horizon, actions_per_token=per_token),
                   flow=replace(cfg.flow, execute_segments=execute))


def test_action_blocks_with_a_horizon_carry_the_next_segments_actions():
    J, F = 4, 3
    actions = torch.arange(16, dtype=torch.float32).reshape(1, 16, 1)  # action t has value t
    blocks, valid = action_blocks(actions, F, J, horizon=3)
    assert blocks.shape == (1, F, 12, 1) and valid.shape == (1, F, 12)
    assert blocks[0, 1, :, 0].tolist() == list(range(12))  # frame 1's four, then those of segments 2 and 3
    assert blocks[0, 2, :, 0].tolist() == list(range(4, 16))
    assert (blocks[0, 0, :4] == 0).all() and not valid[0, 0, :4].any()  # the cold-start chunk leads segment 0's
    assert valid[0, 1:].all()
    _, v = action_blocks(actions[:, :14], F, J, horizon=3)  # past the episode's end: padding
    assert v[0, 2].tolist() == [True] * 10 + [False] * 2 and v[0, 1].all()
    assert torch.equal(action_blocks(actions, F, J, horizon=1)[0], action_blocks(actions, F, J)[0])


@pytest.mark.parametrize("per_token", [1, 4])
def test_horizon_loss_backpropagates_with_a_chunk_of_J_H_noisy_actions_and_J_clean_ones(per_token):
    """per_token = G: the noisy chunk as J H / G tokens of G actions (4: one per segment it covers)."""
    cfg = _horizon(per_token=per_token)
    c = cfg.backbone
    m = _model(cfg)  # away from the adaLN-Zero start, so the gradient reaches the embeddings
    batch = _batch(F=9)
    batch[START] = torch.tensor([0, 3])
    total, terms = m.loss(batch, generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"video", "action", "div", "prog", "total"} and torch.isfinite(total)
    total.backward()
    packed = ("backbone.noisy_action_embed.weight",) if per_token > 1 else ()
    for name in ("backbone.action_out.weight", "backbone.action_embed.weight", "backbone.video_out.weight") + packed:
        assert m.get_parameter(name).grad.abs().sum() > 0, name
    assert m.backbone.action_out.out_features == per_token * c.action_dim and c.noisy_action_tokens == 4 * H // per_token
    seen = []
    _spy_denoise_window(m, seen)
    m.loss(batch, generator=torch.Generator().manual_seed(0))
    B, S = 2, cfg.objective.segments
    assert seen[0]["noisy_action"].shape == (B, S, c.chunk_actions, c.action_dim) and c.chunk_actions == 4 * H
    assert seen[0]["clean_action"].shape == (B, S, c.actions_per_segment, c.action_dim)
    assert seen[0]["clean_keep"].shape == (B, S * (c.tokens_per_frame + c.actions_per_segment))
    m = _model(cfg)
    args = _masked_window(m, 5)  # with memory, clean-KV dropout and hidden video
    args = args[:5] + (torch.randn(2, 8, c.chunk_actions, 8),) + args[6:]
    with torch.no_grad():
        (vv, va), (rv, ra) = m.denoise_window(*args), m.denoise_window(*args, dense=True)
    assert vv.shape == args[1].shape and va.shape == (2, 8, c.chunk_actions, 8)
    assert torch.allclose(vv, rv, atol=1e-5) and torch.allclose(va, ra, atol=1e-5)  # partition == dense mask


def test_horizon_targets_past_the_window_are_the_episodes_actions_and_padding_is_out_of_the_loss():
    """At H = 4 the last segments' chunks reach past the last frame: actions there are targets (the loss changes
    with them) unless masked as padding; at H = 1 they are dropped. Under action regression the noisy chunk is
    all zeros (level 1, zero noise), so the actions enter the loss as targets only."""
    F, J = 9, 4
    base = _batch(F=F)
    base[ACTIONS] = torch.randn(2, J * (F + H - 1), 8, generator=torch.Generator().manual_seed(3))
    base[START] = torch.tensor([F - DEBUG.objective.segments] * 2)  # windows that end at the last frame
    later = dict(base, **{ACTIONS: base[ACTIONS].clone()})
    later[ACTIONS][:, J * (F - 1):] += 1.0  # the actions after the last frame
    masked = {k: dict(v, **{ACTION_MASK: torch.arange(J * (F + H - 1)).expand(2, -1) < J * (F - 1)})
              for k, v in (("base", base), ("later", later))}
    for cfg, differs in ((_horizon(), True), (DEBUG, False)):
        m = _model(replace(cfg, objective=replace(cfg.objective, action_regression=True)))
        m.set_action_stats(-3 * torch.ones(8), 3 * torch.ones(8))

        def loss(b):
            with torch.no_grad():
                return m.loss(b, generator=torch.Generator().manual_seed(0))[1]["action"]

        assert (not torch.allclose(loss(base), loss(later), atol=1e-6)) == differs
        assert torch.allclose(loss(masked["base"]), loss(masked["later"]), atol=1e-7)


@pytest.mark.parametrize("variant,per_token", [("debug", 1), ("debug/lingbot-va", 1), ("debug", 4), ("debug/lingbot-va", 2)])
def test_horizon_stream_predicting_every_E_segments_equals_the_training_forward(variant, per_token):
    """H = 4, E = 2: the stream observes every segment and predicts at segments 1, 3, 5, ...; each prediction is
    the training forward's at that segment on the same inputs and noise, the whole chunk of J H actions, of which
    `predict` returns the first E J to execute; also with the chunk packed G = per_token actions per token."""
    cfg = _horizon(get_preset(variant).model, per_token=per_token)
    J, Jh = cfg.backbone.actions_per_segment, cfg.backbone.chunk_actions
    m = _model(cfg)
    m.set_action_stats(torch.linspace(-2, 0, 8), torch.linspace(1, 3, 8))
    B, F = 2, 9
    g = torch.Generator().manual_seed(1)
    executed = torch.randn(F, B, J, 8, generator=torch.Generator().manual_seed(2))
    real = _latents(B, F, cfg, seed=4)
    policy = m.stream(TEXT, batch=B)
    policy.observe(real[:, 0])
    Z, NV, NA, chunks, decided = [real[:, 0]], [torch.zeros_like(real[:, 0])], [torch.zeros(B, Jh, 8)], [], []
    for i in range(1, F):
        if (i - 1) % E == 0:
            z, a, ex = policy.predict(steps_video=1, steps_action=1, generator=g)
            assert a.shape == (B, E * J, 8) and ex["chunk"].shape == (B, Jh, 8) and ex["noise_action"].shape == (B, Jh, 8)
            assert torch.equal(a, ex["chunk"][:, :E * J])
            NV.append(ex["noise_video"]), NA.append(ex["noise_action"]), chunks.append(ex["chunk"]), decided.append(i)
        else:  # no decision: a real frame, as the driver observes between decisions
            z = real[:, i]
            NV.append(torch.zeros_like(z)), NA.append(torch.zeros(B, Jh, 8))
        Z.append(z)
        policy.observe(z, executed[i])
    Z, NV, NA = torch.stack(Z, 1), torch.stack(NV, 1), torch.stack(NA, 1)
    blocks = torch.cat([torch.zeros(B, 1, J, 8), m.normalize_actions(executed[1:].transpose(0, 1))], 1)
    pz, pa, _ = _teacher_forced(m, Z, blocks, NV, NA)
    assert decided == [1, 3, 5, 7] and pa.shape == (B, F, Jh, 8)
    assert torch.allclose(pz[:, decided], Z[:, decided], atol=1e-4), (pz[:, decided] - Z[:, decided]).abs().max()
    got = torch.stack(chunks, 1)
    assert torch.allclose(pa[:, decided], got, atol=1e-4), (pa[:, decided] - got).abs().max()
    assert (got[:, :, E * J:] - got[:, :, :J].mean(2, keepdim=True)).abs().mean() > 1e-2  # the tail is not a copy


def test_action_horizon_and_executed_segments_are_checked_in_one_line():
    from dimwam.config import PresetError, override

    p = override(get_preset("debug"), ["model.backbone.action_horizon=4", "model.flow.execute_segments=2"])
    assert (p.model.backbone.chunk_actions, p.model.flow.execute_segments) == (16, 2)
    d = get_preset("debug")
    assert (d.model.backbone.action_horizon, d.model.flow.execute_segments) == (1, 1)
    from dimwam.config import Preset, config_from_dict, config_to_dict

    old = config_to_dict(d)  # a checkpoint's config from before the two fields: H = E = 1
    del old["model"]["backbone"]["action_horizon"], old["model"]["flow"]["execute_segments"]
    del old["model"]["backbone"]["actions_per_token"]
    assert config_from_dict(Preset, old) == d
    for bad, needle in [(["model.backbone.action_horizon=0"], "action_horizon must be >= 1, got 0"),
                        (["model.flow.execute_segments=0"], "execute_segments must be >= 1, got 0"),
                        (["model.backbone.action_horizon=2", "model.flow.execute_segments=3"],
                         r"execute_segments \(3\) must be <= backbone.action_horizon \(2\)"),
                        (["model.backbone.actions_per_token=3"], r"actions_per_token \(3\) must divide")]:
        with pytest.raises(PresetError, match=needle) as err:
            override(d, bad)
        assert "\n" not in str(err.value)
    from dimwam.config import with_model

    with pytest.raises(PresetError, match="BC reference has its own chunk"):
        override(with_model(d, "bc"), ["model.backbone.action_horizon=2"])
