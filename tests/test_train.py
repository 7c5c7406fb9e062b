"""`dimwam encode` and `dimwam train` end to end on the debug preset: checkpoints, exact resume, DDP, bad inputs."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from tests.conftest import ROOT, assert_user_error, run_cli


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    """Two put_back_block demonstrations at 32 px, encoded with the debug preset's autoencoder."""
    out = tmp_path_factory.mktemp("enc") / "d"
    p = run_cli("collect", "--task", "put_back_block", "-n", 2, "--out", out, "--workers", 0, "--image-size", 32)
    assert p.returncode == 0, p.stderr[-2000:]
    p = run_cli("encode", out, "--preset", "debug")
    assert p.returncode == 0, p.stderr[-2000:]
    return out


def _prepare(encoded, memory=None):
    from pipeline.train_run import prepare

    return prepare([encoded], "debug", memory, True)


def test_encode_writes_latents_and_is_a_noop_on_rerun(encoded):
    from pipeline.store import EpisodeStore

    s = EpisodeStore.open(encoded / "dataset.zarr")
    assert s.has("latent") and s.attrs["encoder_id"]
    lat = s.read("latent")
    assert lat.shape[0] == s.n_frames and lat.shape[1] == 2  # (F, V, C, h, w), two cameras
    assert (encoded / "encoder" / "weights.safetensors").exists()
    before = (encoded / "dataset.zarr" / "zarr.json").read_text()
    p = run_cli("encode", encoded, "--preset", "debug")
    assert p.returncode == 0 and "nothing to do" in p.stdout + p.stderr
    assert (encoded / "dataset.zarr" / "zarr.json").read_text() == before
    n = s.n_frames  # the no-op's bar opens full: the frames encoded before are not counted as this run's work
    assert f"{n}/{n}" in p.stderr and f" 0/{n}" not in p.stderr, p.stderr


def test_encoder_fit_shows_a_bar(encoded, tmp_path):
    """Fitting the encoder (600 steps, minutes, on the default preset) shows a bar of its steps with the MSE,
    then the encode bar; reusing an encoder opens no fit bar."""
    import shutil

    d = tmp_path / "d"
    shutil.copytree(encoded / "dataset.zarr", d / "dataset.zarr")
    p = run_cli("encode", d, "--preset", "debug")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "fit encoder" in p.stderr and "30/30" in p.stderr and "mse=" in p.stderr, p.stderr
    assert "fit step" not in p.stdout + p.stderr  # the bar replaces the lines
    p = run_cli("encode", d, "--preset", "debug", "--force", "--encoder", encoded / "encoder")
    assert p.returncode == 0 and "fit encoder" not in p.stderr, p.stderr[-2000:]


def test_train_baseline_and_dimwam_write_checkpoints(encoded, tmp_path):
    for memory in ("none", None):
        ck = tmp_path / f"ck_{memory}"
        p = run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 3,
                    *(["--memory", memory] if memory else []))
        assert p.returncode == 0, p.stderr[-2000:]
        for f in ("weights.safetensors", "config.json", "state.pt", "metrics.jsonl", "loss.png"):
            assert (ck / f).exists(), f
        cfg = json.loads((ck / "config.json").read_text())
        rows = [json.loads(x) for x in (ck / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows] == [1, 2, 3]
        assert all(r["loss_total"] > 0 and r["segments_per_s"] > 0 for r in rows)
        if memory == "none":  # the LingBot-VA baseline: same code, no memory, no auxiliary terms
            assert cfg["preset"]["model"]["memory"] is None and "loss_div" not in rows[0]
            assert cfg["preset"]["variant"] == "lingbot-va"  # the checkpoint says which model it is
        else:
            assert cfg["preset"]["model"]["memory"] is not None and "loss_prog" in rows[0]
            assert cfg["preset"]["variant"] is None  # the debug preset's 2 x 4 memory is none of VARIANTS


def test_resume_continues_exactly(encoded, tmp_path):
    """2×N steps with a resume in the middle give the same weights as 2N steps straight (issue 5)."""
    from pipeline.training import train

    preset, episodes, run = _prepare(encoded)
    train(tmp_path / "straight", preset, episodes, run, steps=4, checkpoint_every=100)
    train(tmp_path / "resumed", preset, episodes, run, steps=2, checkpoint_every=100)
    train(tmp_path / "resumed", preset, episodes, run, steps=4, resume=True, checkpoint_every=100)
    a = load_file(str(tmp_path / "straight" / "weights.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "weights.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # and the run really trained: weights moved from a fresh model's
    c = load_file(str(tmp_path / "resumed" / "weights.safetensors"))
    train(tmp_path / "short", preset, episodes, run, steps=1, checkpoint_every=100)
    d = load_file(str(tmp_path / "short" / "weights.safetensors"))
    assert any(not torch.equal(c[k], d[k]) for k in c)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(encoded, tmp_path, monkeypatch):
    from dimwam.wam import WorldActionModel
    from pipeline.errors import DimwamError
    from pipeline.training import train

    preset, episodes, run = _prepare(encoded)
    out = tmp_path / "ck"
    train(out, preset, episodes, run, steps=2, checkpoint_every=1)
    good = load_file(str(out / "weights.safetensors"))
    real = WorldActionModel.loss

    def nan_loss(self, batch, generator=None):
        total, terms = real(self, batch, generator)
        return total * float("nan"), {**terms, "total": terms["total"] * float("nan")}

    monkeypatch.setattr(WorldActionModel, "loss", nan_loss)
    with pytest.raises(DimwamError, match="last good checkpoint \\(step 2\\)"):
        train(out, preset, episodes, run, steps=4, resume=True, checkpoint_every=1)
    kept = load_file(str(out / "weights.safetensors"))
    assert all(torch.equal(good[k], kept[k]) for k in good)
    assert json.loads((out / "config.json").read_text())["step"] == 2


def test_train_bad_inputs(encoded, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(encoded, raw)
    shutil.rmtree(raw / "encoder")
    from pipeline.store import EpisodeStore

    # a dataset without latents: copy the bags-less store without the latent array
    nolat = tmp_path / "nolat"
    p = run_cli("collect", "--task", "put_back_block", "-n", 1, "--out", nolat, "--workers", 0, "--image-size", 32)
    assert p.returncode == 0, p.stderr[-1000:]
    assert_user_error(run_cli("train", nolat, "--out", tmp_path / "x", "--preset", "debug"), "dimwam encode")
    assert_user_error(run_cli("train", encoded, "--out", tmp_path / "x", "--preset", "debgu"), "did you mean")
    # datasets encoded with different encoders
    p = run_cli("encode", nolat, "--preset", "debug")
    assert p.returncode == 0, p.stderr[-1000:]
    assert EpisodeStore.open(nolat / "dataset.zarr").attrs["encoder_id"] != EpisodeStore.open(encoded / "dataset.zarr").attrs["encoder_id"]
    assert_user_error(run_cli("train", encoded, nolat, "--out", tmp_path / "x", "--preset", "debug"), "different encoders")
    # --resume with another config
    ck = tmp_path / "ck"
    assert run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 1, "--memory", "none").returncode == 0
    assert_user_error(run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 2, "--resume"), "--resume",
                      "preset.model.memory: null ->", "--memory")
    # an existing non-empty --out without --resume; the checkpoint stays intact
    before = (ck / "weights.safetensors").read_bytes()
    assert_user_error(run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 2), "--resume")
    assert (ck / "weights.safetensors").read_bytes() == before
    # a checkpoint another `dimwam train` is writing (it holds the lock): refused, nothing written
    from pipeline.training import checkpoint_lock

    with checkpoint_lock(tmp_path / "busy"):
        assert_user_error(run_cli("train", encoded, "--out", tmp_path / "busy", "--preset", "debug", "--steps", 1),
                          "another dimwam process")
    assert not (tmp_path / "busy").exists()
    # latents of another preset's shape
    assert_user_error(run_cli("train", encoded, "--out", tmp_path / "y", "--preset", "default"), "--preset default")
    # the same number of cameras under other names: the latent shape agrees, the names do not
    import zarr

    swapped = tmp_path / "swapped"
    shutil.copytree(encoded, swapped)
    zarr.open_group(str(swapped / "dataset.zarr"), mode="r+").attrs["cameras"] = ["front", "head"]
    assert_user_error(run_cli("train", swapped, "--out", tmp_path / "z", "--preset", "debug"),
                      "cameras are front,head", "expects head,front")
    assert not (tmp_path / "z").exists()


def test_empty_dataset_is_refused(tmp_path):
    from pipeline.store import EpisodeStore

    EpisodeStore.create(tmp_path / "e" / "dataset.zarr", {"frame_stride": 4})
    assert_user_error(run_cli("train", tmp_path / "e", "--out", tmp_path / "x", "--preset", "debug"), "no episodes")


@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_ddp_two_cpu_processes(encoded, tmp_path):
    """The same command under torchrun with 2 CPU processes (gloo) trains and writes one checkpoint."""
    ck = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
                        "-m", "stages", "train", str(encoded), "--out", str(ck), "--preset", "debug", "--steps", "2"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = [json.loads(x) for x in (ck / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and (ck / "weights.safetensors").exists()


@pytest.mark.parametrize("frames, segments", [(80, 30), (31, 30), (12, 30)])
def test_training_windows_cover_every_segment_alike(frames, segments):
    """The paper trains whole episodes: no segment, the first action chunks and the final decision included,
    may be seen much less often than the middle ones (a start uniform in [0, F - S] saw segment 1 in 2 of 51
    windows at F = 80, the middle ones in 30). Every segment is covered at least S / (F + S - 1) of the time,
    and none more than twice that."""
    from pipeline.training import window_span

    gen = torch.Generator().manual_seed(0)
    cover = torch.zeros(frames)
    n = 20000
    for _ in range(n):
        start, stop = window_span(frames, segments, gen)
        assert 0 <= start < stop <= frames and stop - start == min(frames, segments)
        cover[start:stop] += 1
    p = cover / n
    floor = min(1.0, segments / (frames + segments - 1))
    assert p.min() >= 0.93 * floor, (p.min(), floor)
    assert p.max() <= 2 * max(floor, p.min()), (p.max(), p.min())  # clamping favours the ends, at most 2x


def test_batches_carry_the_actions_an_action_horizon_needs_past_the_window():
    """With action horizon H a row carries the (H - 1) J actions after its window's, the targets of its last
    segments' chunks, from the episode; past the episode's end they are padding (mask False). H = 1: as before."""
    from dimwam.wam import ACTION_MASK, ACTIONS, EPISODE_FRAMES, NUM_FRAMES
    from pipeline.dataset import Episode
    from pipeline.training import batch_windows

    J, H, S = 4, 4, 5
    episodes = [Episode(torch.zeros(F, 1, 2, 2, 2), torch.arange(F * J, dtype=torch.float32)[:, None].expand(-1, 3),
                        torch.arange(F * J) < F * J - 2, "x", "t", "M(1)", 0) for F in (7, 12)]
    for horizon in (1, H):
        b = batch_windows(episodes, S, 16, torch.Generator().manual_seed(0), horizon)
        Fm = int(b[NUM_FRAMES].max())
        assert b[ACTIONS].shape == (16, (Fm + horizon - 1) * J, 3)
        for r, stop in enumerate(b[NUM_FRAMES].tolist()):
            e = episodes[0] if b[EPISODE_FRAMES][r] == 7 else episodes[1]
            t = min((stop + horizon - 1) * J, e.actions.shape[0])
            assert torch.equal(b[ACTIONS][r, :t], e.actions[:t]) and not b[ACTIONS][r, t:].any()
            assert torch.equal(b[ACTION_MASK][r, :t], e.action_mask[:t]) and not b[ACTION_MASK][r, t:].any()
    ends = b[NUM_FRAMES] == b[EPISODE_FRAMES]  # windows at an episode's end: their last chunks run past it
    assert set(b[EPISODE_FRAMES][ends].tolist()) == {7, 12}


def test_set_changes_the_preset_and_is_recorded(encoded, tmp_path):
    ck = tmp_path / "ck"
    p = run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 1, "--set", "model.backbone.patch=1",
                "--set", "train.lr=0.002")
    assert p.returncode == 0, p.stderr[-2000:]
    cfg = json.loads((ck / "config.json").read_text())["preset"]
    assert cfg["model"]["backbone"]["patch"] == 1 and cfg["train"]["lr"] == 0.002
    # resuming without the same --set names the difference; a typo is a one-line error
    assert_user_error(run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 2, "--resume",
                              "--set", "train.lr=0.002"), "preset.model.backbone.patch: 1 -> 2", "--set")
    assert_user_error(run_cli("train", encoded, "--out", tmp_path / "x", "--preset", "debug", "--set",
                              "model.backbone.pach=1"), "did you mean 'patch'")
    assert_user_error(run_cli("train", encoded, "--out", tmp_path / "x", "--preset", "debug", "--set",
                              "train.precision=fp16"), "precision", "bf16")


def test_bf16_precision_trains_under_autocast_and_keeps_fp32_weights(encoded, tmp_path):
    """train.precision=bf16: the same step's loss moves (the forward ran in bfloat16), the weights stay float32."""
    losses = {}
    for prec in ("fp32", "bf16"):
        ck = tmp_path / prec
        p = run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 1, "--set", f"train.precision={prec}")
        assert p.returncode == 0, p.stderr[-2000:]
        assert json.loads((ck / "config.json").read_text())["preset"]["train"]["precision"] == prec
        losses[prec] = json.loads((ck / "metrics.jsonl").read_text().splitlines()[0])["loss_total"]
        assert {t.dtype for t in load_file(ck / "weights.safetensors").values()} == {torch.float32}
    assert losses["fp32"] != losses["bf16"] and losses["bf16"] == pytest.approx(losses["fp32"], rel=0.05)


def test_lr_schedules():
    """Linear warm-up, then constant (the default) or a cosine down to 0 at the run's last step."""
    from pipeline.training import lr_at

    assert lr_at(0, 1.0, 10) == pytest.approx(0.1) and lr_at(9, 1.0, 10) == 1.0 and lr_at(500, 1.0, 10) == 1.0
    cos = [lr_at(s, 1.0, 10, "cosine", 110) for s in range(110)]
    assert cos[:10] == [lr_at(s, 1.0, 10) for s in range(10)]  # the warm-up is the same
    assert cos[10] == 1.0 and cos[-1] == pytest.approx(0.0, abs=1e-12) and cos[59] > 0.5 > cos[60]  # half-way
    assert all(a >= b for a, b in zip(cos[10:], cos[11:]))
    with pytest.raises(ValueError, match="lr_schedule"):
        from dimwam.config import TrainConfig

        TrainConfig(lr_schedule="linear")


def test_cosine_run_ends_at_zero_rate_and_old_checkpoints_resume(encoded, tmp_path):
    """`--set train.lr_schedule=cosine` reaches rate 0 at the last step; a checkpoint written before a preset field
    existed (its config.json lacks it) resumes, the missing field taking its default."""
    from dataclasses import replace

    from pipeline.training import train

    preset, episodes, run = _prepare(encoded)
    cosine = replace(preset, train=replace(preset.train, lr_schedule="cosine", warmup=1))
    train(tmp_path / "cos", cosine, episodes, run, steps=3, checkpoint_every=100)
    rows = [json.loads(ln) for ln in (tmp_path / "cos" / "metrics.jsonl").read_text().splitlines()]
    lr = cosine.train.lr
    assert [r["lr"] for r in rows] == pytest.approx([lr, lr, 0.0], abs=1e-12)  # warm-up, full rate, 0 at the end

    old = tmp_path / "old"
    train(old, preset, episodes, run, steps=1, checkpoint_every=100)
    cfg = json.loads((old / "config.json").read_text())
    del cfg["preset"]["train"]["lr_schedule"]
    (old / "config.json").write_text(json.dumps(cfg))
    train(old, preset, episodes, run, steps=2, resume=True, checkpoint_every=100)
    assert json.loads((old / "config.json").read_text())["step"] == 2


def test_resumed_progress_bar_counts_only_this_runs_steps(encoded, tmp_path):
    """`dimwam train --resume`: the bar opens at the checkpoint's step, so its rate and time left are this
    run's (it showed steps/s as if the resumed steps had just been made: an ETA of minutes for hours of work).
    collect and replay open theirs the same way (stages.progress)."""
    ck = tmp_path / "ck"
    assert run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 2).returncode == 0
    p = run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 4, "--resume")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "2/4" in p.stderr and "0/4" not in p.stderr, p.stderr



# -- damaged checkpoints (issue 27): one line naming the file, in every command that reads one ---------------


@pytest.fixture(scope="module")
def checkpoint(encoded, tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "ck"
    p = run_cli("train", encoded, "--out", out, "--preset", "debug", "--steps", 1)
    assert p.returncode == 0, p.stderr[-2000:]
    return out


def _truncate_weights(ck):
    w = ck / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:1000])


def _garble_config(ck):
    (ck / "config.json").write_text('{"broken')


def _weights_of_another_model(ck):
    from safetensors.torch import save_file

    state = load_file(str(ck / "weights.safetensors"))
    state.pop(sorted(state)[0])
    save_file(state, str(ck / "weights.safetensors"))


DAMAGE = {"truncated weights": (_truncate_weights, "weights.safetensors cannot be read"),
          "garbled config": (_garble_config, "config.json cannot be read"),
          "weights that do not match the config": (_weights_of_another_model, "does not match the model")}


def _damaged_copy(checkpoint, tmp_path, damage):
    """A copy of the checkpoint with `damage` done to it, and the words its refusal must contain."""
    ck = tmp_path / "ck"
    shutil.copytree(checkpoint, ck)
    make, needle = DAMAGE[damage]
    make(ck)
    return ck, needle


@pytest.mark.parametrize("damage", [d if d == "truncated weights" else pytest.param(d, marks=pytest.mark.slow)
                                    for d in DAMAGE])  # the fast tier runs the commands on one kind of damage
def test_a_damaged_checkpoint_is_refused_in_one_line_by_every_reader(encoded, checkpoint, tmp_path, damage):
    from pipeline.errors import DimwamError
    from pipeline.training import load_model

    ck, needle = _damaged_copy(checkpoint, tmp_path, damage)
    assert_user_error(run_cli("replay", ck, "--task", "put_back_block", "-n", 1, "--out", tmp_path / "ev",
                              "--workers", 0, "--no-bags"), needle, str(ck), "train again")
    assert_user_error(run_cli("train", encoded, "--out", ck, "--preset", "debug", "--steps", 2, "--resume"),
                      needle, str(ck))
    with pytest.raises(DimwamError, match=needle):  # diagnostics/ and pipeline/teacher_forced.py load this way
        load_model(ck)


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_checkpoint_is_refused_by_load_model_and_resume(encoded, checkpoint, tmp_path, damage):
    """In-process, every kind of damage: what replay's workers and `train --resume` call."""
    from pipeline.errors import DimwamError
    from pipeline.training import load_model, train

    ck, needle = _damaged_copy(checkpoint, tmp_path, damage)
    with pytest.raises(DimwamError, match=needle) as err:
        load_model(ck)
    assert "\n" not in str(err.value) and "no earlier copy is kept" in str(err.value)
    preset, episodes, run = _prepare(encoded)
    with pytest.raises(DimwamError, match=needle):
        train(ck, preset, episodes, run, steps=2, resume=True, checkpoint_every=100)
    # a save interrupted between its two renames left the previous checkpoint: the message points at it
    shutil.copytree(checkpoint, ck.with_name("ck.old"))
    with pytest.raises(DimwamError, match=r"previous checkpoint is kept in .*ck\.old"):
        load_model(ck)


# -- damaged dataset chunks (issue 27): train and encode refuse them in one line --------------------------


@pytest.mark.parametrize("array,how,commands", [pytest.param("data/action", "corrupt", ["train"], marks=pytest.mark.slow),
                                                ("data/latent", "missing", ["train", "encode"]),
                                                ("data/image_head", "corrupt", ["encode"])])
def test_train_and_encode_refuse_a_damaged_chunk_in_one_line(encoded, tmp_path, array, how, commands):
    """Both refuse any missing chunk (a listing, before work starts) and a corrupt one in what they read (train
    reads actions and latents, encode the images)."""
    d = tmp_path / "d"
    shutil.copytree(encoded, d)
    chunk = next(p for p in sorted((d / "dataset.zarr" / array / "c").rglob("*")) if p.is_file())
    if how == "missing":
        chunk.unlink()
    else:
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0x01  # one flipped bit: the crc32c codec fails the read
        chunk.write_bytes(bytes(data))
    argv = {"train": ("train", d, "--out", tmp_path / "ck", "--preset", "debug", "--steps", 1),
            "encode": ("encode", d, "--preset", "debug", "--force")}
    for args in (argv[c] for c in commands):
        assert_user_error(run_cli(*args), f"{array} chunk", how, f"dimwam collect --repair {d}")
    assert not (tmp_path / "ck").exists()


def test_repair_of_damaged_latents_reencodes_only_their_episodes(encoded, tmp_path):
    """A missing latent chunk: `collect --repair` re-collects nothing and marks its episodes stale; `encode` then
    redoes just those frames, and the latents equal the undamaged ones bit for bit."""
    from pipeline.store import LATENT, EpisodeStore

    d = tmp_path / "d"
    shutil.copytree(encoded, d)
    (d / "dataset.zarr" / "data" / LATENT / "c" / "0" / "0" / "0" / "0" / "0").unlink()
    p = run_cli("collect", "--repair", d, "--workers", 0)
    assert p.returncode == 0 and "0 episodes re-collected" in p.stdout and "latents stale for" in p.stdout, p.stderr
    s = EpisodeStore.open(d / "dataset.zarr")
    stale = s.stale(LATENT)
    assert stale and not s.has(LATENT)
    assert_user_error(run_cli("train", d, "--out", tmp_path / "ck", "--preset", "debug"), "stale", "dimwam encode")
    p = run_cli("encode", d, "--preset", "debug")
    assert p.returncode == 0 and f"of the repaired episodes {stale} re-encoded" in p.stdout + p.stderr, p.stderr
    a, b = EpisodeStore.open(encoded / "dataset.zarr"), EpisodeStore.open(d / "dataset.zarr")
    assert b.has(LATENT) and b.stale(LATENT) == [] and (a.read(LATENT) == b.read(LATENT)).all()
    assert a.attrs == b.attrs
