"""The behaviour-cloning reference (`dimwam train --model bc`, dimwam/bc.py): its objective, its closed loop, and
the pipeline end to end on the debug preset (train, resume, replay, tables)."""
from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from dimwam.bc import BCConfig, BCPolicy
from dimwam.config import PresetError, get_preset, override, with_model
from tests.conftest import assert_user_error, run_cli

TASK = "put_back_block"


def _model(**bc):
    p = with_model(get_preset("debug"), "bc").for_task("M(1)")
    if bc:
        p = replace(p, model=replace(p.model, bc=replace(p.model.bc, **bc)))
    torch.manual_seed(0)
    return BCPolicy(p.model), p


def _batch(B=3, F_=20, J=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = get_preset("debug").model.backbone
    return {"latents": torch.randn(B, F_, c.cameras, c.latent_channels, c.latent_size, c.latent_size, generator=g),
            "actions": torch.randn(B, F_ * J, c.action_dim, generator=g),
            "action_mask": torch.arange(F_ * J)[None].expand(B, -1) < F_ * J - 6,
            "num_frames": torch.tensor([F_, F_ - 3, F_][:B]), "start": torch.tensor([0, 9, 14][:B])}


def test_with_model_makes_a_memory_free_bc_preset_and_refuses_unknown_models():
    p = with_model(get_preset("default"), "bc")
    assert p.model.memory is None and not p.model.progress_head and p.model.bc.window == p.model.backbone.window
    assert p.model.bc.frames == 10 and p.train.lr_schedule == "cosine"  # every 3rd frame of the 30-frame window
    assert with_model(get_preset("default"), "wam") == get_preset("default")
    with pytest.raises(PresetError, match="did you mean 'bc'"):
        with_model(get_preset("default"), "bcc")
    with pytest.raises(ValueError, match="execute"):
        BCConfig(chunk=4, execute=8)
    assert override(p, ["model.bc.chunk=4", "model.bc.execute=4"]).model.bc.chunk == 4
    # a preset whose world action model predicts a longer action horizon: the BC keeps its own chunk
    h4 = override(get_preset("default"), ["model.backbone.action_horizon=4", "model.flow.execute_segments=2"])
    q = with_model(h4, "bc")
    assert (q.model.backbone.action_horizon, q.model.flow.execute_segments) == (1, 1) and q.model.bc.chunk == 16


def test_context_frames_are_every_nth_back_from_the_newest_clamped_at_frame_zero():
    m, _ = _model(window=7, frame_every=3)  # frames k-6, k-3, k
    assert m.context_index(torch.tensor(10)).tolist() == [4, 7, 10]
    assert m.context_index(torch.tensor(4)).tolist() == [0, 1, 4]


def test_loss_is_the_masked_chunk_mse_of_each_decision(one_thread):
    """The batched objective (frame features computed once per row) equals predicting decision by decision."""
    m, p = _model()
    batch = _batch()
    J, L = p.model.backbone.actions_per_segment, p.model.bc.chunk
    S = p.model.objective.segments
    loss, terms = m.loss(batch)
    a = F.pad(m.normalize_actions(batch["actions"]), (0, 0, 0, L))
    mask = F.pad(batch["action_mask"], (0, L))
    num, den = 0.0, 0
    with torch.no_grad():
        num, den = _per_decision(m, batch, a, mask, J, L, S)
    assert float(loss.detach()) == pytest.approx(num / den, rel=1e-5)
    assert set(terms) == {"action", "total"}


def _per_decision(m, batch, a, mask, J, L, S):
    num, den = 0.0, 0
    for b in range(batch["latents"].shape[0]):
        for k in range(int(batch["start"][b]), min(int(batch["start"][b]) + S, int(batch["num_frames"][b]))):
            feat = m.frame_features(batch["latents"][b, m.context_index(torch.tensor(k))])[None]
            last = a[b, max(J * k - 1, 0)][None]
            pred = m.act(feat, last, torch.tensor([k > 0]))[0]  # (L, A)
            err = ((pred - a[b, J * k:J * k + L]) ** 2).mean(-1)
            num, den = num + float((err * mask[b, J * k:J * k + L]).sum()), den + int(mask[b, J * k:J * k + L].sum())
    return num, den


def test_stream_predicts_what_training_sees_and_executes_its_horizon(one_thread):
    m, p = _model()
    m.set_action_stats(-2 * torch.ones(8), 2 * torch.ones(8))
    m.eval()
    batch = _batch(B=1)
    lat, act = batch["latents"], batch["actions"]
    J = p.model.backbone.actions_per_segment
    s = m.stream("any instruction", batch=1)
    for k in range(12):
        s.observe(lat[:, k], act[:, J * (k - 1):J * k] if k else None)
        _, a, extras = s.predict()
        feat = m.frame_features(lat[0, m.context_index(torch.tensor(k))])[None]
        last = m.normalize_actions(act[:, J * k - 1]) if k else torch.zeros(1, 8)
        want = m.denormalize_actions(m.act(feat, last, torch.tensor([k > 0])))
        assert torch.allclose(extras["chunk"], want, atol=1e-5), k
        assert a.shape == (1, p.model.bc.execute, 8) and torch.equal(a, extras["chunk"][:, :p.model.bc.execute])


def test_flow_objective_trains_on_the_velocity_and_samples_by_euler(one_thread):
    """objective "flow": the loss is the velocity MSE of dimwam/flow.py at a drawn level; one Euler step from
    noise e gives e - v(e, 1), and noise_scale 0 makes the chunk deterministic."""
    m, p = _model(objective="flow")
    batch = _batch(B=1)
    batch["start"] = torch.tensor([5])
    loss, _ = m.loss(batch, torch.Generator().manual_seed(0))
    assert loss > 0 and torch.isfinite(loss)
    loss.backward()
    assert all(q.grad is not None for q in m.mlp.parameters())
    feat = m.frame_features(batch["latents"][0, m.context_index(torch.tensor(7))])[None]
    last, has = torch.zeros(1, 8), torch.tensor([True])
    with torch.no_grad():
        e = torch.randn(1, p.model.bc.chunk, 8, generator=torch.Generator().manual_seed(3))
        one = m.sample(feat, last, has, torch.Generator().manual_seed(3), steps=1)
        assert torch.allclose(one, e - m.act(feat, last, has, e, torch.ones(1)), atol=1e-6)
        a, b = (m.sample(feat, last, has, torch.Generator().manual_seed(s), noise_scale=0.0) for s in (1, 2))
        assert torch.equal(a, b)


def test_flow_sample_prediction_trains_on_the_clean_chunk_and_samples_by_the_same_euler(one_thread):
    """flow.action_prediction "sample": the loss is the chunk MSE of the network's output at a drawn level (not
    the velocity's), and sampling integrates v = (x_s - x^) / s, so one step from noise lands on x^(e, 1)."""
    m, p = _model(objective="flow")
    p = override(p, ["model.flow.action_prediction=sample"])
    m = BCPolicy(p.model)
    batch = _batch(B=1)
    batch["start"] = torch.tensor([5])
    loss, _ = m.loss(batch, torch.Generator().manual_seed(0))
    # the same draws as the loss: one level per decision, then the noise
    g = torch.Generator().manual_seed(0)
    J, L, S = p.model.backbone.actions_per_segment, p.model.bc.chunk, p.model.objective.segments
    n = min(S, 20 - 5)
    sig = torch.rand((n,), generator=g)
    e = torch.randn((n, L, 8), generator=g)
    a = F.pad(m.normalize_actions(batch["actions"]), (0, 0, 0, L))
    mask = F.pad(batch["action_mask"], (0, L))
    num = den = 0.0
    with torch.no_grad():
        for i, k in enumerate(range(5, 5 + n)):
            feat = m.frame_features(batch["latents"][0, m.context_index(torch.tensor(k))])[None]
            x = a[0, J * k:J * k + L]
            x_s = (1 - sig[i]) * x + sig[i] * e[i]
            err = ((m.act(feat, a[0, J * k - 1][None], torch.tensor([True]), x_s[None], sig[i:i + 1])[0] - x) ** 2).mean(-1)
            num, den = num + float((err * mask[0, J * k:J * k + L]).sum()), den + float(mask[0, J * k:J * k + L].sum())
    assert float(loss.detach()) == pytest.approx(num / den, rel=1e-4)
    feat = m.frame_features(batch["latents"][0, m.context_index(torch.tensor(7))])[None]
    last, has = torch.zeros(1, 8), torch.tensor([True])
    with torch.no_grad():
        e = torch.randn(1, L, 8, generator=torch.Generator().manual_seed(3))
        one = m.sample(feat, last, has, torch.Generator().manual_seed(3), steps=1)
        assert torch.allclose(one, m.act(feat, last, has, e, torch.ones(1)), atol=1e-6)
        many = m.sample(feat, last, has, torch.Generator().manual_seed(3), steps=4)
        assert torch.isfinite(many).all() and not torch.allclose(many, one)
    with pytest.raises(ValueError, match="action_prediction"):
        override(p, ["model.flow.action_prediction=epsilon"])


def test_execute_must_be_a_whole_number_of_segments():
    with pytest.raises(ValueError, match="multiple"):
        _model(chunk=8, execute=6)


# --- the pipeline, end to end on the debug preset -------------------------------------------------------------

@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bc")
    data = root / "data"
    for args in [("collect", "--task", TASK, "-n", 1, "--out", data, "--workers", 0, "--image-size", 32),
                 ("encode", data, "--preset", "debug"),
                 ("train", data, "--out", root / "bc", "--preset", "debug", "--model", "bc", "--steps", 2),
                 ("replay", root / "bc", "--task", TASK, "-n", 1, "--out", root / "eval", "--workers", 0,
                  "--max-steps", 40)]:
        proc = run_cli(*args)
        assert proc.returncode == 0, f"dimwam {args[0]} failed:\n{proc.stderr[-3000:]}"
    return root


def test_bc_trains_resumes_and_replays_with_its_own_rows(bc_run):
    root = bc_run
    cfg = json.loads((root / "bc" / "config.json").read_text())
    assert cfg["preset"]["model"]["bc"]["chunk"] == 16 and cfg["preset"]["model"]["memory"] is None
    proc = run_cli("train", root / "data", "--out", root / "bc", "--preset", "debug", "--model", "bc", "--steps", 3,
                   "--resume")
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = [json.loads(x) for x in (root / "bc" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and all(r["loss_action"] > 0 for r in rows)
    rec = [json.loads(x) for x in (root / "eval" / "rollouts.jsonl").read_text().splitlines()]
    assert len(rec) == 1 and rec[0]["model"] == "bc" and rec[0]["n_steps"] == 40
    # one decision per 8 executed actions (the receding horizon), not per 4-step segment
    assert rec[0]["actions_per_decision"] == 8 and rec[0]["decisions"] == 5
    assert "| bc |" in (root / "eval" / "results.md").read_text()


def test_bc_rollout_bag_has_the_chunks_and_no_memory(bc_run):
    from pipeline.bag import BagReader, decode_array, find_bags

    (bag,) = find_bags(bc_run / "eval" / "bags" / "bc")
    topics = {t for t, _, _ in BagReader(bag).messages()}
    assert "/prediction/action" in topics and not any(t.startswith("/memory") for t in topics)
    chunks = [decode_array(m)[0] for _, _, m in BagReader(bag).messages(["/prediction/action"])]
    assert len(chunks) == 5 and chunks[0].shape == (16, 8)


def test_bc_refuses_memory_options_and_unknown_models(bc_run, tmp_path):
    data = bc_run / "data"
    assert_user_error(run_cli("train", data, "--out", tmp_path / "x", "--preset", "debug", "--model", "bc",
                              "--memory", "4x8"), "--model bc has no memory")
    assert_user_error(run_cli("train", data, "--out", tmp_path / "y", "--preset", "debug", "--model", "wan"),
                      "unknown model 'wan'", "did you mean 'wam'")
    # a BC checkpoint resumed as the world action model is another configuration: refused in one line
    assert_user_error(run_cli("train", data, "--out", bc_run / "bc", "--preset", "debug", "--resume"),
                      "other settings")
