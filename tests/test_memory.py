"""Contract tests for dimwam/memory.py (DHEM, paper Sec. III-B to III-E).

`reference_update` (dimwam/memory_reference.py) is a deliberately simple one-bank transcription of Algorithm 1 on
Python lists; the batched `write_events` must agree with it bank by bank on every return path. bench/memory.py
times against it too.
"""

import math

import pytest
import torch

from dimwam.memory import (
    DHEM, Branch, EventWriter, MemoryConfig, MemoryReader, MemoryState, ProgressHead, diversity_loss,
    merge_priority, progress_loss, progress_targets, write_events,
)
from dimwam.memory_reference import event_stream, from_banks, reference_write_banks, to_banks

# -----------------------------------------------------------------------------
# helpers


def sparse_start(state: MemoryState) -> MemoryState:
    """An initialised memory holding only anchor and latest, its middle invalid: the one kind of state in
    which Algorithm 1's invalid-middle-slot branch is reached."""
    middle = torch.zeros_like(state.valid)
    middle[..., 1:-1] = True
    return MemoryState(state.tokens.masked_fill(middle[..., None], 0), state.time.masked_fill(middle, 0),
                       state.mass.masked_fill(middle, 0), state.valid & ~middle)


def empty_episode(state: MemoryState, b: int) -> MemoryState:
    """The state with episode b's memory uninitialised, as when a new episode takes over that batch row."""
    keep = (torch.arange(state.valid.shape[0]) != b)[:, None, None]  # (B, 1, 1)
    return MemoryState(state.tokens * keep[..., None], state.time * keep, state.mass * keep, state.valid & keep)


def assert_same_state(a: MemoryState, b: MemoryState):
    assert torch.equal(a.valid, b.valid)
    torch.testing.assert_close(a.time, b.time, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.mass, b.mass, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.tokens, b.tokens, rtol=0, atol=1e-12)


def bank(tokens, times, masses=None, valid=None) -> MemoryState:
    """One episode, one bank from per-slot lists (float64)."""
    m = torch.tensor(tokens, dtype=torch.float64)[None, None]  # (1, 1, N, D)
    t = torch.tensor(times, dtype=torch.float64)[None, None]
    a = torch.ones_like(t) if masses is None else torch.tensor(masses, dtype=torch.float64)[None, None]
    v = torch.ones_like(t, dtype=torch.bool) if valid is None else torch.tensor(valid)[None, None]
    return MemoryState(m, t, a, v)


def write1(state, u, t, tau=None):
    return write_events(state, torch.tensor(u, dtype=torch.float64)[None, None], t, tau, return_branch=True)


# -----------------------------------------------------------------------------
# Algorithm 1: batched implementation against the loop reference


@pytest.mark.parametrize("B,K,N,D,T,sparse,per_episode_t", [
    (2, 1, 32, 8, 90, False, False),  # K = 1, N = 32: the paper's 1x32 ablation
    (2, 8, 12, 16, 50, False, True),  # the paper's 8x12
    (3, 4, 8, 5, 40, True, False),  # 4x8, from an anchor + latest state: the invalid-middle-slot branch
    (2, 2, 4, 3, 30, True, True),  # the smallest bank: a single eligible pair
])
def test_algorithm1_matches_loop_reference_on_every_return_path(B, K, N, D, T, sparse, per_episode_t):
    """Algorithm 1 (all return paths), eq:merge_priority .. eq:mass_merge: batched == per-bank loop.
    Halfway, episode 0 starts over, so one call mixes the initial fill with the other paths."""
    stream = event_stream(B, K, D, T, seed=B * 1000 + K * 100 + N)
    offset = torch.arange(B, dtype=torch.float64) * 7 if per_episode_t else torch.zeros(B, dtype=torch.float64)
    state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
    ref = to_banks(state)  # the reference's banks, Python lists
    taken = torch.zeros(len(Branch), dtype=torch.long)
    for i in range(T):
        t = offset + i if per_episode_t else i
        state, branch = write_events(state, stream[i], t, return_branch=True)
        ref_branch = reference_write_banks(ref, stream[i], t, float(N - 1))
        if i == 0 and sparse:
            state, ref = sparse_start(state), to_banks(sparse_start(from_banks(ref)))
        if i == T // 2 and not sparse:
            state, ref = empty_episode(state, 0), to_banks(empty_episode(from_banks(ref), 0))
        assert torch.equal(branch, ref_branch), f"segment {i}"
        assert_same_state(state, from_banks(ref))
        taken += torch.bincount(branch.flatten(), minlength=len(Branch))
    expected = set(Branch) - ({Branch.EVICT_DUPLICATE} if sparse else {Branch.FILL_INVALID})
    assert {b for b in Branch if taken[b] > 0} == expected, dict(zip([b.name for b in Branch], taken.tolist()))


def test_write_events_follows_input_dtype_and_t_forms():
    """eq:memory_state timestamps are floats in the candidates' dtype; t may be an int or a (B,) tensor."""
    c = torch.randn(2, 3, 4)
    s32 = write_events(MemoryState.empty(2, 3, 5, 4, dtype=torch.float64), c, 0)
    assert s32.tokens.dtype == s32.time.dtype == s32.mass.dtype == torch.float32 and s32.valid.dtype == torch.bool
    a = write_events(s32, c + 1, 3)
    b = write_events(s32, c + 1, torch.tensor([3, 3]))
    assert_same_state(a.to(dtype=torch.float64), b.to(dtype=torch.float64))


# -----------------------------------------------------------------------------
# invariants after every write


def test_invariants_after_every_write():
    """Algorithm 1 post-conditions: anchor fixed, chronological slots, N valid slots, mass conservation."""
    B, K, N, D, T = 2, 8, 12, 16, 60
    stream = event_stream(B, K, D, T, seed=3)
    state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
    assert not state.initialized.any() and not state.valid.any()
    kept = torch.zeros(B, K, dtype=torch.float64)  # writes not discarded, per bank
    for i in range(T):
        state, branch = write_events(state, stream[i], i, return_branch=True)
        kept += branch != Branch.DISCARD
        if i == 0:
            anchor = (state.tokens[:, :, 0].clone(), state.time[:, :, 0].clone(), state.mass[:, :, 0].clone())
        assert state.initialized.all() and state.valid.all()  # exactly N valid slots once initialised
        assert torch.equal(state.tokens[:, :, 0], anchor[0]) and torch.equal(state.time[:, :, 0], anchor[1])
        assert torch.equal(state.mass[:, :, 0], anchor[2])  # slot 1 unchanged after initialisation
        assert (state.time[..., 1:] >= state.time[..., :-1]).all()  # chronological, anchor <= middle <= latest
        duplicates = (state.time[..., 1:] == state.time[..., :1]).sum(-1)  # initialisation copies left
        torch.testing.assert_close(state.mass.sum(-1), kept + duplicates, rtol=0, atol=1e-12)
    assert (duplicates == 0).all() and (state.mass[..., 1:-1] > 1).any()  # the stream reached merging


# -----------------------------------------------------------------------------
# hand-computed cases


def test_merge_priority_hand_values():
    """eq:merge_priority: (1 + cos) / 2 * exp(-|dt| / tau)."""
    e1, e2 = torch.tensor([1.0, 0.0], dtype=torch.float64), torch.tensor([0.0, 1.0], dtype=torch.float64)
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    assert merge_priority(e1, 3 * e1, t(1.0), t(1.0), 4.0) == pytest.approx(1.0)
    assert merge_priority(e1, e2, t(1.0), t(3.0), 4.0) == pytest.approx(0.5 * math.exp(-0.5))
    assert merge_priority(e1, -e1, t(0.0), t(2.0), 4.0) == pytest.approx(0.0)
    assert merge_priority(e1, torch.zeros(2, dtype=torch.float64), t(0.0), t(0.0), 4.0) == pytest.approx(0.5)


def test_first_writes_fill_then_evict_initialisation_duplicates():
    """Algorithm 1 lines 4-16: initial fill, latest duplicate replaced, middle duplicates evicted in turn."""
    s, br = write1(MemoryState.empty(1, 1, 4, 2, dtype=torch.float64), [1.0, 0.0], 0)
    assert br.item() == Branch.INIT and s.valid.all() and s.time.tolist() == [[[0, 0, 0, 0]]]
    assert s.mass.tolist() == [[[1, 1, 1, 1]]]
    s, br = write1(s, [0.0, 1.0], 1)
    assert br.item() == Branch.REPLACE_LATEST and s.time.tolist() == [[[0, 0, 0, 1]]]
    s, br = write1(s, [0.0, 2.0], 2)
    assert br.item() == Branch.EVICT_DUPLICATE and s.time.tolist() == [[[0, 0, 1, 2]]]
    s, br = write1(s, [0.0, 3.0], 3)
    assert br.item() == Branch.EVICT_DUPLICATE and s.time.tolist() == [[[0, 1, 2, 3]]]
    assert s.tokens[0, 0, :, 1].tolist() == [0.0, 1.0, 2.0, 3.0]


def test_invalid_middle_slot_receives_latest():
    """Algorithm 1 lines 17-21: e_N moves to the first invalid middle slot, the candidate goes to slot N."""
    s = bank([[1, 0], [2, 0], [0, 0], [0, 0], [3, 0]], [0, 1, 0, 0, 2], [1, 1, 0, 0, 1],
             [True, True, False, False, True])
    s, br = write1(s, [4.0, 0.0], 3)
    assert br.item() == Branch.FILL_INVALID
    assert s.valid.tolist() == [[[True, True, True, False, True]]] and s.time.tolist() == [[[0, 1, 2, 0, 3]]]
    assert s.tokens[0, 0, :, 0].tolist() == [1, 2, 3, 0, 4]


def test_discard_rule_on_equality_and_merge_below_it():
    """eq:new_event_redundancy, eq:adaptive_write_threshold: discard iff rho_new >= rho(p*, q*)."""
    s = bank([[9, 9], [1, 0], [1, 0], [0, 1]], [0, 1, 2, 3])  # one middle pair: cos 1, dt 1
    rho_star = math.exp(-1 / 3)  # tau = N - 1 = 3
    # rho_new: same direction as the latest, dt 1 -> exactly rho_star: discarded, bank unchanged
    out, br = write1(s, [0.0, 5.0], 4)
    assert br.item() == Branch.DISCARD
    assert_same_state(out, s)
    assert merge_priority(s.tokens[0, 0, 3], torch.tensor([0.0, 5.0], dtype=torch.float64),
                          torch.tensor(3.0), torch.tensor(4.0), 3.0) == pytest.approx(rho_star)
    # slightly off the latest's direction -> rho_new < rho_star: the pair merges to make room
    out, br = write1(s, [0.1, 5.0], 4)
    assert br.item() == Branch.MERGE
    assert out.time.tolist() == [[[0, 1.5, 3, 4]]] and out.mass.tolist() == [[[1, 2, 1, 1]]]
    assert out.tokens[0, 0].tolist() == [[9, 9], [1, 0], [0, 1], [0.1, 5.0]]


def test_mass_weighted_fusion():
    """eq:mass_merge: token and timestamp weighted by accumulated mass, masses summed."""
    s = bank([[7, 7], [2, 0], [0, 4], [1, 1]], [0, 1, 5, 6], [1, 3, 1, 1])
    out, br = write1(s, [-1.0, -1.0], 7)  # antiparallel to the latest: rho_new = 0 < rho*
    assert br.item() == Branch.MERGE
    assert out.tokens[0, 0, 1].tolist() == [1.5, 1.0]  # (3*(2,0) + 1*(0,4)) / 4
    assert out.time[0, 0].tolist() == [0, 2.0, 6, 7]  # (3*1 + 1*5) / 4 = 2
    assert out.mass[0, 0].tolist() == [1, 4, 1, 1]


def test_merge_ties_take_the_earliest_pair():
    """eq:selected_merge_pair: equal priorities -> the earliest adjacent middle pair merges."""
    a, b = [1.0, 2.0], [2.0, -1.0]
    s = bank([[5, 5], a, b, a, b, [3, 3]], [0, 1, 2, 3, 4, 5])  # three pairs, cos(a, b) = 0, dt = 1 each
    out, br = write1(s, [-3.0, -3.0], 6)
    assert br.item() == Branch.MERGE
    assert out.time[0, 0].tolist() == [0, 1.5, 3, 4, 5, 6]


def test_custom_tau_changes_the_decision():
    """eq:merge_priority tau: a long decay makes the distant pair as redundant as its cosine says."""
    s = bank([[9, 9], [1, 0], [1, 0.2], [0, 1]], [0, 1, 9, 10])  # similar pair, far apart in time
    _, br_short = write1(s, [0.3, 1.0], 11, tau=1.0)
    _, br_long = write1(s, [0.3, 1.0], 11, tau=1000.0)
    assert br_short.item() == Branch.DISCARD and br_long.item() == Branch.MERGE


# -----------------------------------------------------------------------------
# gradients and truncation


def test_gradient_flows_across_writes_and_stops_at_detach():
    """Stored tokens are mass-weighted means of candidates (eq:mass_merge): d(sum of tokens)/d(candidates)
    sums to one per slot and dimension, reaches early candidates, and stops at MemoryState.detach()."""
    B, K, N, D, T = 2, 3, 6, 4, 25
    stream = event_stream(B, K, D, T, seed=5).requires_grad_(True)
    state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
    for i in range(T):
        state = write_events(state, stream[i], i)
    state.tokens.sum().backward()
    g = stream.grad  # (T, B, K, D)
    torch.testing.assert_close(g.sum(), torch.tensor(B * K * N * D, dtype=torch.float64))
    assert (g[1:T - N].abs().sum((1, 2, 3)) > 0).sum() >= 2  # older, non-anchor candidates get gradient
    assert (state.mass[..., 1:-1] > 1).any()  # and some of them through merges

    stream.grad = None
    state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
    for i in range(T):
        if i == 10:
            state = state.detach()
        state = write_events(state, stream[i], i)
    state.tokens.sum().backward()
    assert (stream.grad[:10] == 0).all() and stream.grad[10:].abs().sum() > 0


def test_write_events_gradcheck():
    """eq:mass_merge and the slot gathers are differentiable: numerical == analytic Jacobian (gradcheck) for a
    write that merges, discards and fills."""
    B, K, N, D = 2, 3, 4, 2
    stream = event_stream(B, K, D, 12, seed=0)
    state = MemoryState.empty(B, K, N, D, dtype=torch.float64)
    for i in range(11):
        state = write_events(state, stream[i], i)
    state = empty_episode(state, 1)  # episode 1 takes the initial fill
    _, branch = write_events(state, stream[11], 11, return_branch=True)
    assert {Branch.INIT, Branch.DISCARD, Branch.MERGE} <= set(branch.flatten().tolist())

    def f(tokens, candidates):
        return write_events(MemoryState(tokens, state.time, state.mass, state.valid), candidates, 11).tokens

    inputs = (state.tokens.clone().requires_grad_(), stream[11].clone().requires_grad_())
    assert torch.autograd.gradcheck(f, inputs, fast_mode=True)


# -----------------------------------------------------------------------------
# writing


def test_event_writer_matches_bank_conditioned_extraction():
    """eq:bank_normalization, eq:bank_conditioned_extraction, recomputed bank by bank; masked tokens ignored."""
    cfg = MemoryConfig(banks=3, slots=4, dim=8, proj_dim=5, ffn_mult=2)
    w = EventWriter(cfg).double()
    x = torch.randn(2, 7, 8, dtype=torch.float64)
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[1, 4:] = False
    u = w(x, mask)
    assert u.shape == (2, 3, 8)
    for b in range(2):
        h = w.ln_x(x[b, mask[b]])  # (L_b, D)
        for k in range(3):
            r = w.ln_q(w.queries[k])
            a = torch.softmax(h @ w.w_h.weight.T @ (w.w_q.weight @ r) / math.sqrt(5), dim=0)
            s = a @ h
            torch.testing.assert_close(u[b, k], s + w.ffn(w.ln_o(s)))
    x2 = x.clone()
    x2[1, 4:] = 100.0
    torch.testing.assert_close(w(x2, mask), u)
    assert not torch.allclose(u[:, 0], u[:, 1])  # bank queries give different candidates


# -----------------------------------------------------------------------------
# reading


def reading_state(B=2, K=3, N=4, D=5):
    n, k = torch.meshgrid(torch.arange(N), torch.arange(K), indexing="xy")  # (K, N) each
    tokens = (100 * k + n).double()[None, :, :, None].expand(B, K, N, D).clone()  # token encodes (k, n)
    valid = torch.ones(B, K, N, dtype=torch.bool)
    valid[1, 2, 1] = False
    return MemoryState(tokens, torch.zeros(B, K, N, dtype=torch.float64), torch.ones(B, K, N, dtype=torch.float64),
                       valid)


def test_reader_order_coordinates_bank_embedding_and_mask():
    """eq:memory_readout slot-major/bank-minor order with b_k; eq:slot_temporal_coordinate pi_n."""
    B, K, N, D = 2, 3, 4, 5
    reader = MemoryReader(MemoryConfig(banks=K, slots=N, dim=D)).double()
    with torch.no_grad():
        reader.bank_embedding.copy_(torch.arange(K, dtype=torch.float64)[:, None] * 0.5 + torch.zeros(K, D))
    state = reading_state(B, K, N, D)
    before = state.tokens.clone()
    out = reader(state, torch.tensor([10.0, 30.0]))
    assert out.tokens.shape == (B, N * K, D) and out.positions.shape == out.mask.shape == (B, N * K)
    for n in range(N):
        for k in range(K):
            j = n * K + k
            assert out.positions[:, j].tolist() == [10.0 - 2 * (N - 1 - n), 30.0 - 2 * (N - 1 - n)]
            for b in range(B):
                if b == 1 and (k, n) == (2, 1):
                    assert not out.mask[b, j] and (out.tokens[b, j] == 0).all()  # invalid slot masked, zeroed
                else:
                    assert out.mask[b, j] and (out.tokens[b, j] == 100 * k + n + 0.5 * k).all()
    assert out.positions[0, -1] == 10.0  # the latest slot sits at the current segment's coordinate
    assert torch.equal(state.tokens, before) and list(reader.buffers()) == []  # reading caches nothing


# -----------------------------------------------------------------------------
# auxiliary objectives


def test_progress_targets():
    """eq:progress_ratio, eq:progress_loss: y = min(floor(B i / (T - 1)), B - 1); 0 when T = 1."""
    assert progress_targets(0, 1, 10).item() == 0
    assert progress_targets(torch.arange(4), 4, 10).tolist() == [0, 3, 6, 9]
    assert progress_targets(torch.arange(11), 11, 10).tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9]
    assert progress_targets(torch.tensor([3, 0, 6]), torch.tensor([7, 1, 7]), 10).tolist() == [5, 0, 9]


def test_progress_loss_is_negative_log_probability_of_target():
    """eq:progress_loss: -log p_{i, y_i}, batch mean."""
    logits = torch.tensor([[1.0, 2.0, 0.5], [0.0, 0.0, 3.0]])
    y = torch.tensor([1, 0])
    p = logits.softmax(-1)
    expected = -(p[0, 1].log() + p[1, 0].log()) / 2
    torch.testing.assert_close(progress_loss(logits, y), expected)


def test_progress_head_pools_only_valid_tokens():
    """eq:progress_prediction: Pool is the mean over valid memory tokens."""
    head = ProgressHead(MemoryConfig(banks=2, slots=4, dim=5, progress_bins=7))
    tokens = torch.randn(2, 8, 5)
    mask = torch.rand(2, 8) > 0.3
    mask[:, 0] = True
    logits = head(tokens, mask)
    assert logits.shape == (2, 7)
    torch.testing.assert_close(head(tokens.masked_fill(~mask[..., None], 50.0), mask), logits)
    pooled = torch.stack([tokens[b, mask[b]].mean(0) for b in range(2)])
    torch.testing.assert_close(logits, head.proj(head.ln(pooled)))


def test_diversity_loss_orthogonal_identical_and_single_bank():
    """eq:bank_mean, eq:diversity_loss: 0 for orthogonal bank means, 1 for identical, 0 for K = 1."""
    eye = torch.eye(4, dtype=torch.float64)
    ortho = eye[:3, None, :].expand(3, 5, 4)[None]  # (1, 3, 5, 4), bank k's tokens all e_k
    z = torch.zeros(1, 3, 5, dtype=torch.float64)
    v = torch.ones(1, 3, 5, dtype=torch.bool)
    assert diversity_loss(MemoryState(ortho, z, z, v)).item() == pytest.approx(0.0)
    same = (2 * eye[0]).expand(1, 3, 5, 4)
    assert diversity_loss(MemoryState(same, z, z, v)).item() == pytest.approx(1.0)
    assert diversity_loss(MemoryState(same[:, :1], z[:, :1], z[:, :1], v[:, :1])).item() == 0.0
    half = torch.stack([eye[0], (eye[0] + eye[1]) / 2])[None, :, None].expand(1, 2, 5, 4)  # 45 degrees
    assert diversity_loss(MemoryState(half, z[:, :2], z[:, :2], v[:, :2])).item() == pytest.approx(0.5)
    junk = ortho.clone()
    junk[0, 1, 0] = 1000 * eye[0]  # an invalid slot must not enter the bank mean
    v2 = v.clone()
    v2[0, 1, 0] = False
    assert diversity_loss(MemoryState(junk, z, z, v2)).item() == pytest.approx(0.0)


# -----------------------------------------------------------------------------
# the top module and config


def test_dhem_end_to_end_float64_with_truncated_backprop():
    """DHEM writes, reads, scores progress and diversity in float64; gradients reach the writer and b_k."""
    cfg = MemoryConfig(banks=4, slots=5, dim=8, proj_dim=4, ffn_mult=2, progress_bins=3)
    dhem = DHEM(cfg).double()
    state = dhem.init_state(2)
    assert state.tokens.dtype == torch.float64 and not state.initialized.any()
    feats = torch.randn(9, 2, 6, 8, dtype=torch.float64)
    for i in range(9):
        if i % 4 == 0:
            state = state.detach()  # four-segment truncated backpropagation
        state = dhem.write(state, feats[i], i)
    readout = dhem.read(state, pi_cur=20.0)
    loss = progress_loss(dhem.progress(readout), progress_targets(torch.tensor([8, 8]), 9, 3)) + diversity_loss(state)
    loss.backward()
    assert state.initialized.all() and torch.isfinite(loss)
    assert dhem.writer.queries.grad.abs().sum() > 0 and dhem.reader.bank_embedding.grad.abs().sum() > 0


def test_config_validation_and_decay_default():
    assert MemoryConfig(slots=12).decay == 11.0 and MemoryConfig(tau=2.5).decay == 2.5
    for bad in (dict(slots=3), dict(banks=0), dict(tau=0.0), dict(progress_bins=0)):
        with pytest.raises(ValueError):
            MemoryConfig(**bad)
    with pytest.raises(ValueError):
        write_events(MemoryState.empty(1, 2, 4, 3), torch.zeros(1, 3, 3), 0)
