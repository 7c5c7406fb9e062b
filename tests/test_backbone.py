"""Contract tests for dimwam/backbone.py, dimwam/masks.py and dimwam/flow.py: the block mask rule by rule, shapes, RoPE, flow maths."""

import pytest
import torch

from dimwam.backbone import Backbone, BackboneConfig, apply_rope, tokenize_instruction
from dimwam.masks import block_mask, cat_tokens, memory_mask
from dimwam.flow import FlowConfig, add_noise, euler_sample, sample_sigma, shift_sigma, sigma_schedule, velocity_target


pytestmark = pytest.mark.usefixtures("one_thread")


CFG = BackboneConfig(d_model=32, layers=2, heads=2, ffn_mult=2, latent_channels=4, latent_size=8, cameras=2,
                     patch=4, window=3, text_vocab=64, text_len=16, freq_dim=16)

# -----------------------------------------------------------------------------
# the block mask (docs/design.md, "Model"; LingBot-VA FlexAttnFunc._get_mask_mod)

S, NV, NA, W = 6, 2, 1, 3  # segments, video tokens per frame, action tokens per segment, window


def _sequence():
    """Metadata of [noisy video | clean video | noisy action | clean action] for S segments."""
    seg_v, seg_a = torch.arange(S).repeat_interleave(NV), torch.arange(S).repeat_interleave(NA)
    seg = torch.cat([seg_v, seg_v, seg_a, seg_a])
    action = torch.cat([torch.zeros(2 * S * NV, dtype=torch.bool), torch.ones(2 * S * NA, dtype=torch.bool)])
    noisy = torch.cat([torch.ones(S * NV), torch.zeros(S * NV), torch.ones(S * NA), torch.zeros(S * NA)]).bool()
    return seg, action, noisy


def _visible(kind_q, kind_k):
    """(S, S) bool: does a token of kind_q in segment i see some token of kind_k in segment j? kinds 'nv','cv','na','ca'."""
    seg, action, noisy = _sequence()
    mask = block_mask(seg, action, noisy, seg, action, noisy, W)
    kinds = {"nv": ~action & noisy, "cv": ~action & ~noisy, "na": action & noisy, "ca": action & ~noisy}
    out = torch.zeros(S, S, dtype=torch.bool)
    for i in range(S):
        for j in range(S):
            q = kinds[kind_q] & (seg == i)
            k = kinds[kind_k] & (seg == j)
            sub = mask[q][:, k]
            assert sub.all() or not sub.any(), "visibility must be uniform within a (kind, segment) block"
            out[i, j] = sub.any()
    return out


def _rule(fn):
    return torch.tensor([[bool(fn(i, j)) and 0 <= i - j < W for j in range(S)] for i in range(S)])


def test_clean_video_sees_clean_blocks_up_to_its_own():
    # clean video k is block 2k: clean video j <= k (block 2j <= 2k), clean action j < k (block 2j+1 <= 2k)
    assert torch.equal(_visible("cv", "cv"), _rule(lambda i, j: j <= i))
    assert torch.equal(_visible("cv", "ca"), _rule(lambda i, j: j < i))


def test_clean_action_sees_clean_blocks_up_to_its_own():
    # clean action k is block 2k+1: clean video j <= k and clean action j <= k
    assert torch.equal(_visible("ca", "cv"), _rule(lambda i, j: j <= i))
    assert torch.equal(_visible("ca", "ca"), _rule(lambda i, j: j <= i))


def test_noisy_video_sees_strictly_earlier_clean_blocks_and_its_own_noisy_block():
    assert torch.equal(_visible("nv", "cv"), _rule(lambda i, j: j < i))  # not its own clean frame
    assert torch.equal(_visible("nv", "ca"), _rule(lambda i, j: j < i))
    assert torch.equal(_visible("nv", "nv"), _rule(lambda i, j: j == i))
    assert not _visible("nv", "na").any()  # another block's noisy tokens


def test_noisy_actions_see_their_segments_clean_video():
    assert torch.equal(_visible("na", "cv"), _rule(lambda i, j: j <= i))  # block 2k < 2k+1: the frame they lead to
    assert torch.equal(_visible("na", "ca"), _rule(lambda i, j: j < i))
    assert torch.equal(_visible("na", "na"), _rule(lambda i, j: j == i))
    assert not _visible("na", "nv").any()


def test_clean_tokens_never_see_noisy_ones():
    for q in ("cv", "ca"):
        for k in ("nv", "na"):
            assert not _visible(q, k).any()


def test_window_limits_every_rule():
    seg, action, noisy = _sequence()
    mask = block_mask(seg, action, noisy, seg, action, noisy, W)
    far = (seg[:, None] - seg[None, :]) >= W
    assert not mask[far].any()
    assert mask[(seg[:, None] - seg[None, :]) == W - 1].any()  # the oldest segment in the window is still seen
    assert not mask[seg[:, None] < seg[None, :]].any()  # never the future


def test_no_query_is_left_without_keys():
    seg, action, noisy = _sequence()
    assert block_mask(seg, action, noisy, seg, action, noisy, 1).any(dim=1).all()


def test_memory_is_visible_only_to_noisy_tokens_of_its_segment():
    seg, action, noisy = _sequence()
    M = 3
    m_seg = torch.arange(S).repeat_interleave(M)
    m_valid = torch.ones(2, S * M, dtype=torch.bool)
    m_valid[1, 1] = False  # an invalid slot of segment 0 in the second row
    mm = memory_mask(seg, noisy, m_seg, m_valid)  # (B, L, S M)
    assert mm.shape == (2, seg.numel(), S * M)
    assert not mm[:, ~noisy].any()  # clean tokens (the cacheable ones) never see memory
    expect = noisy[:, None] & (seg[:, None] == m_seg[None, :])
    assert torch.equal(mm[0], expect)
    assert not mm[1, :, 1].any() and torch.equal(mm[1, :, 2], expect[:, 2])


def test_partition_regroups_the_dense_mask_and_refuses_masks_it_cannot_split():
    from dimwam.masks import Tokens, partition

    seg, action, noisy = _sequence()
    L = seg.numel()
    tok = Tokens(torch.zeros(1, L, 4), None, None, None, seg, action, noisy)
    mask = block_mask(seg, action, noisy, seg, action, noisy, W)[None]
    M = 3
    mm = memory_mask(seg, noisy, torch.arange(S).repeat_interleave(M), torch.ones(1, S * M, dtype=torch.bool))
    lay = partition(tok, mask, mm, S)
    assert lay.noisy.shape == (S, NV + NA) and (seg[lay.noisy] == torch.arange(S)[:, None]).all()
    assert torch.equal(lay.mask_clean[0], mask[0][~noisy][:, ~noisy])
    Lc = int((~noisy).sum())
    for s in range(S):  # each noisy row: its clean keys, its own block's noisy keys, its own memory
        rows = lay.noisy[s]
        assert torch.equal(lay.mask_noisy[0, s, :, :Lc], mask[0][rows][:, ~noisy])
        assert torch.equal(lay.mask_noisy[0, s, :, Lc:Lc + NV + NA], mask[0][rows][:, lay.noisy[s]])
        assert lay.mask_noisy[0, s, :, Lc + NV + NA:].all()
    bad = mask.clone()
    bad[0, lay.noisy[3, 0], lay.noisy[2, 0]] = True  # a noisy token seeing another segment's noisy token
    with pytest.raises(ValueError, match="not partitionable"):
        partition(tok, bad, None, S)


# -----------------------------------------------------------------------------
# shapes, tokens, RoPE


def _backbone():
    torch.manual_seed(0)
    bb = Backbone(CFG)
    with torch.no_grad():  # leave adaLN-Zero: outputs must depend on inputs for these tests
        for p in bb.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return bb


def test_patchify_roundtrip_and_camera_layout():
    bb = Backbone(CFG)
    z = torch.randn(2, 3, CFG.cameras, CFG.latent_channels, CFG.latent_size, CFG.latent_size)
    patches = bb.patchify(z)
    assert patches.shape == (2, 3, CFG.tokens_per_frame, CFG.latent_channels * CFG.patch ** 2)
    assert torch.equal(bb.unpatchify(patches), z)
    # token (row 0, column Q/2) is the first patch of camera 1: cameras sit side by side
    Q = CFG.cameras * CFG.latent_size // CFG.patch
    first_cam1 = z[0, 0, 1, :, :CFG.patch, :CFG.patch]  # (C, p, p)
    assert torch.equal(patches[0, 0, Q // 2], first_cam1.reshape(-1))


def test_forward_shapes_and_heads():
    bb = _backbone()
    B, Sg = 2, 3
    z = torch.randn(B, Sg, CFG.cameras, CFG.latent_channels, CFG.latent_size, CFG.latent_size)
    a = torch.randn(B, Sg, CFG.actions_per_segment, CFG.action_dim)
    frame = torch.arange(Sg).float().expand(B, Sg)
    seg = torch.arange(Sg)
    tok = cat_tokens([bb.video_tokens(z, torch.rand(B, Sg), frame, seg, True),
                      bb.action_tokens(a, torch.rand(B, Sg), frame, seg, True)])
    L = Sg * (CFG.tokens_per_frame + CFG.actions_per_segment)
    assert tok.x.shape == (B, L, CFG.d_model) and tok.mod.shape == (B, L, 6, CFG.d_model) and tok.pos.shape == (B, L, 3)
    ids, tmask = bb.tokenize(["pick the red block"] * B)
    mask = block_mask(tok.segment, tok.action, tok.noisy, tok.segment, tok.action, tok.noisy, CFG.window)[None]
    hidden, kv = bb(tok, mask, bb.text(ids), tmask)
    assert hidden.shape == (B, L, CFG.d_model)
    assert len(kv) == CFG.layers and kv[0][0].shape == (B, CFG.heads, L, CFG.head_dim)
    nv = Sg * CFG.tokens_per_frame
    assert bb.video_head(hidden[:, :nv]).shape == z.shape
    assert bb.action_head(hidden[:, nv:]).shape == a.shape


def test_fresh_backbone_predicts_zero_velocity():
    bb = Backbone(CFG)  # adaLN-Zero: heads start at zero
    z = torch.randn(1, 1, CFG.cameras, CFG.latent_channels, CFG.latent_size, CFG.latent_size)
    tok = bb.video_tokens(z, torch.rand(1, 1), torch.zeros(1, 1), torch.arange(1), True)
    ids, tmask = bb.tokenize("x")
    hidden, _ = bb(tok, torch.ones(1, tok.x.shape[1], tok.x.shape[1], dtype=torch.bool), bb.text(ids), tmask)
    assert bb.video_head(hidden).abs().max() == 0


def test_action_positions_lie_between_frames():
    bb = Backbone(CFG)
    pos = bb._positions_action(torch.tensor([[3.0]]))  # segment 3: actions leading from frame 2 to frame 3
    f = pos[0, :, 0]
    assert (f > 2).all() and (f < 3).all() and (f.diff() > 0).all()
    assert (pos[0, :, 1:] == -1).all()


def test_action_positions_of_a_longer_chunk_continue_where_the_next_segments_place_theirs():
    bb = Backbone(CFG)
    J = CFG.actions_per_segment
    frame = torch.tensor([[3.0, 4.0]])
    chunk = bb._positions_action(frame, 3 * J).reshape(1, 2, 3 * J, 3)  # action horizon 3: segments k .. k + 2
    single = bb._positions_action(frame[0] + torch.arange(3.0)[:, None]).reshape(3, 2, J, 3)  # those segments'
    assert torch.equal(chunk[0, :, :J], single[0])  # the first J: exactly where a J-action chunk puts them
    assert torch.allclose(chunk[0], single.permute(1, 0, 2, 3).reshape(2, 3 * J, 3), atol=1e-6)
    assert (chunk[0, :, :, 0].diff() > 0).all() and (chunk[0, 0, J:, 0] > 3).all()  # past the frame k = 3


def test_rope_scores_depend_only_on_position_differences():
    bb = Backbone(CFG)
    q, k = torch.randn(1, 1, 1, CFG.head_dim), torch.randn(1, 1, 1, CFG.head_dim)

    def score(pq, pk):
        cq, ck = bb.rope(torch.tensor([[pq]])), bb.rope(torch.tensor([[pk]]))
        return (apply_rope(q, cq) * apply_rope(k, ck)).sum()

    a = score([5.0, 1.0, 2.0], [2.5, 0.0, -1.0])
    b = score([15.0, 3.0, 7.0], [12.5, 2.0, 4.0])  # same offsets
    c = score([15.0, 3.0, 7.0], [12.0, 2.0, 4.0])
    assert torch.allclose(a, b, atol=1e-4) and not torch.allclose(a, c, atol=1e-4)
    assert torch.allclose(apply_rope(q, bb.rope(torch.zeros(1, 1, 3))), q)  # rotation by zero


def test_instruction_tokens_are_deterministic_and_padded():
    ids, mask = tokenize_instruction(["Put the block back.", "put the BLOCK back"], 64, 8)
    assert torch.equal(ids[0], ids[1]) and ids[0, 0] == 1  # case/punctuation-insensitive, BOS first
    assert mask.sum(1).tolist() == [5, 5] and (ids[:, 5:] == 0).all()
    assert tokenize_instruction("a " * 20, 64, 8)[1].all()  # truncated to max_len


def test_config_validation():
    with pytest.raises(ValueError, match="divisible by heads"):
        BackboneConfig(d_model=30, heads=4)
    with pytest.raises(ValueError, match="latent_size"):
        BackboneConfig(latent_size=6, patch=4)


# -----------------------------------------------------------------------------
# flow matching (dimwam/flow.py)


def test_shift_maps_unit_interval_and_pushes_towards_noise():
    s = torch.linspace(0, 1, 11)
    t = shift_sigma(s, 5.0)
    assert t[0] == 0 and t[-1] == 1 and (t[1:-1] > s[1:-1]).all()
    assert torch.allclose(shift_sigma(s, 1.0), s)
    assert torch.allclose(shift_sigma(torch.tensor(0.5), 5.0), torch.tensor(5 * 0.5 / 3))


def test_noising_and_target():
    x, e = torch.randn(2, 3, 4), torch.randn(2, 3, 4)
    sigma = torch.tensor([[0.0, 0.5, 1.0], [1.0, 0.25, 0.0]])
    xs = add_noise(x, e, sigma)
    assert torch.allclose(xs[0, 0], x[0, 0]) and torch.allclose(xs[0, 2], e[0, 2])
    assert torch.allclose(xs[0, 1], 0.5 * x[0, 1] + 0.5 * e[0, 1])
    v = velocity_target(x, e)
    assert torch.allclose(xs + (0 - sigma[..., None]) * v, x)  # one exact Euler step to s = 0 recovers x


def test_sample_sigma_shapes_and_range():
    s = sample_sigma((4, 7), 5.0, generator=torch.Generator().manual_seed(0))
    assert s.shape == (4, 7) and (s >= 0).all() and (s < 1).all()
    assert sample_sigma((1000,), 5.0).mean() > 0.6  # shifted towards noise (uniform would give 0.5)
    assert (sample_sigma((100,), 5.0, high=0.5) <= 5 * 0.5 / 3 + 1e-6).all()


def test_euler_sampler_integrates_the_exact_velocity():
    x0, e = torch.randn(3, 5), torch.randn(3, 5)
    sched = sigma_schedule(4, 5.0)
    assert sched[0] == 1 and sched[-1] == 0 and (sched.diff() < 0).all()
    # the straight-line field v = e - x0 is integrated exactly by Euler at any step count
    out = euler_sample(lambda x, s: e - x0, e, steps=3, shift=5.0)
    assert torch.allclose(out, x0, atol=1e-5)
    calls = []
    euler_sample(lambda x, s: calls.append(s) or torch.zeros_like(x), e, steps=1, shift=5.0)
    assert len(calls) == 1 and torch.equal(calls[0], torch.ones(3))  # one step = one evaluation at s = 1


def test_flow_config_validation():
    with pytest.raises(ValueError):
        FlowConfig(steps_video=0)
    with pytest.raises(ValueError):
        FlowConfig(shift_video=0)
