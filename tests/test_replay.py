"""End-to-end tests of `dimwam replay` and `dimwam analyze` (issue 6), plus the Foxglove layout.

One tiny pipeline is built once for the module by the real CLI: collect 1 put_back_block demonstration at
32 px, encode and train on the `debug` preset for one step, with memory ("dimwam") and without ("lingbot", the
`--memory none` baseline), then replay both on 2 held-out seeds for 40 control steps (10 decisions) in-process.
Untrained policies fail, which is fine: these tests check what is written, not how well it works.

- rollout bags: read back with `BagReader` and, independently, rosbags' `AnyReader`: the demonstration topics
  plus /prediction/*, /memory/bank_<k>/*, /memory/tokens, /progress, with the shapes and counts the policy
  promises (pipeline/policy.py); the memory-free baseline has predictions but no memory or progress topics;
- tables: results.md/csv/json exist, n per cell equals the episodes, SR equals rollouts.jsonl;
- resumability: a rollout missing from rollouts.jsonl is redone, the logged ones are not rerun;
- the seed guard (range and training stores), and bad inputs (one-line `error:`, no traceback);
- analyze: the figures, the note for the baseline, `--bag`, the PCA maths, one-line errors;
- foxglove/dimwam_layout.json: every panel is placed and every message path resolves in a real bag.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.analysis import choose_rollouts, read_trace, rollout_bags, token_pca
from pipeline.analysis import analyze as run_analysis
from pipeline.bag import BagReader, decode_array, decode_image, find_bags
from pipeline.errors import DimwamError
from pipeline.evaluate import check_checkpoint, check_seeds, outcome_rows
from pipeline.policy import TOKENS_EVERY
from pipeline.seeds import EVAL_SEED_BASE
from pipeline.store import EpisodeStore

from conftest import ROOT

TASK = "put_back_block"
EPISODES, MAX_STEPS = 2, 40
SEEDS = [EVAL_SEED_BASE + i for i in range(EPISODES)]
MEM, BASE = "dimwam", "lingbot"  # checkpoint dir names = model names in the tables
DEMO_TOPICS = ("/camera/head/image/compressed", "/camera/front/image/compressed", "/joint_states", "/tf",
               "/action", "/task/stage", "/task/stage_index", "/episode/info")


@pytest.fixture(scope="module")
def run(tmp_path_factory, cli):
    root = tmp_path_factory.mktemp("replay")
    data, out = root / "data", root / "eval"
    steps = [
        ("collect", "--task", TASK, "-n", 1, "--out", data, "--workers", 0, "--image-size", 32),
        ("encode", data, "--preset", "debug"),
        ("train", data, "--out", root / MEM, "--preset", "debug", "--steps", 1),
        ("train", data, "--out", root / BASE, "--preset", "debug", "--steps", 1, "--memory", "none"),
        ("replay", root / MEM, root / BASE, "--task", TASK, "-n", EPISODES, "--out", out, "--workers", 0,
         "--max-steps", MAX_STEPS),
    ]
    for args in steps:
        proc = cli(*args)
        assert proc.returncode == 0, f"dimwam {args[0]} failed:\n{proc.stderr[-3000:]}"
    cfg = json.loads((root / MEM / "config.json").read_text())
    return SimpleNamespace(root=root, data=data, out=out, mem=root / MEM, base=root / BASE, stdout=proc.stdout,
                           memory=cfg["preset"]["model"]["memory"], J=cfg["preset"]["model"]["backbone"]["actions_per_segment"])


def _bag(run, model, seed=SEEDS[0]) -> Path:
    return run.out / "bags" / model / f"{TASK}_{seed:07d}"


def _arrays(bag, topic):
    return [decode_array(m)[0] for _, _, m in BagReader(bag).messages([topic])]


def _rollouts(out):
    return [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines() if line]


def _copy_ckpt(run, name) -> Path:
    dst = run.root / "copies" / name
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(run.mem, dst)
    return dst


def _edit_config(ckpt, fn):
    cfg = json.loads((ckpt / "config.json").read_text())
    fn(cfg)
    (ckpt / "config.json").write_text(json.dumps(cfg))


# --- rollout bags ----------------------------------------------------------------------------------------

def test_one_complete_bag_per_model_and_seed(run):
    for model in (MEM, BASE):
        bags = find_bags(run.out / "bags" / model)
        assert [b.name for b in bags] == [f"{TASK}_{s:07d}" for s in SEEDS]
        for b, seed in zip(bags, SEEDS):
            meta = BagReader(b).metadata
            assert (meta["model"], meta["task"], meta["seed"], meta["n_steps"]) == (model, TASK, seed, MAX_STEPS)
            assert Path(meta["checkpoint"]) == (run.root / model).resolve()
    assert not list((run.out / "bags").rglob("*.partial"))


def test_memory_bag_has_predictions_memory_and_progress(run):
    bag = _bag(run, MEM)
    r = BagReader(bag)
    K, N, D = run.memory["banks"], run.memory["slots"], run.memory["dim"]
    T = -(-MAX_STEPS // run.J)  # decisions: one every J control steps
    memory_topics = {f"/memory/bank_{k}/{kind}" for k in range(K) for kind in ("time", "mass", "valid")}
    predicted = {"/prediction/head/image/compressed", "/prediction/front/image/compressed", "/prediction/action",
                 "/progress"}
    assert set(DEMO_TOPICS) | memory_topics | predicted | {"/memory/tokens"} <= set(r.topics)
    assert not any(t.startswith("/memory/bank_") and t not in memory_topics for t in r.topics)
    for t in memory_topics | predicted:
        assert r.topics[t].count == T, t
    assert r.topics["/joint_states"].count == MAX_STEPS
    assert r.topics["/camera/head/image/compressed"].count == -(-MAX_STEPS // 4)  # frame_stride 4
    # tokens every TOKENS_EVERY decisions, and once more at the end (PolicyDriver.finish)
    assert r.topics["/memory/tokens"].count == -(-T // TOKENS_EVERY) + 1
    assert all(tok.shape == (K, N, D) for tok in _arrays(bag, "/memory/tokens"))
    actions = [decode_array(m) for _, _, m in r.messages(["/prediction/action"])]
    assert all(a.shape == (run.J, 8) and len(labels) == 8 for a, labels in actions)
    imgs = [decode_image(m) for _, _, m in r.messages(["/prediction/head/image/compressed"])]
    assert all(i.shape == (32, 32, 3) and i.dtype == np.uint8 for i in imgs)
    prog = np.stack(_arrays(bag, "/progress"))  # (T, B) probabilities
    assert prog.shape == (T, run.memory["progress_bins"]) and np.allclose(prog.sum(1), 1) and (prog >= 0).all()
    time = np.stack(_arrays(bag, "/memory/bank_0/time"))  # (T, N)
    valid = np.stack(_arrays(bag, "/memory/bank_0/valid"))
    mass = np.stack(_arrays(bag, "/memory/bank_0/mass"))
    assert set(np.unique(valid)) <= {0.0, 1.0} and valid[-1].all()  # the first write fills every slot
    d = np.arange(T)[:, None]
    assert (time[valid > 0] <= np.broadcast_to(d, time.shape)[valid > 0]).all()  # no event from the future
    assert (mass[valid > 0] >= 1).all() and (mass[valid == 0] == 0).all()


def test_bags_are_readable_by_plain_rosbags(run):
    from rosbags.highlevel import AnyReader

    with AnyReader([_bag(run, MEM)]) as reader:
        conns = [c for c in reader.connections if c.topic == "/prediction/front/image/compressed"]
        assert conns and conns[0].msgtype == "sensor_msgs/msg/CompressedImage"
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
    assert msgs and all(m.format == "jpeg" and m.header.frame_id == "front" for m in msgs)


def test_baseline_bag_has_predictions_but_no_memory(run):
    topics = set(BagReader(_bag(run, BASE)).topics)
    assert {"/prediction/head/image/compressed", "/prediction/action"} <= topics
    assert not any(t.startswith("/memory") or t == "/progress" for t in topics)


# --- tables ----------------------------------------------------------------------------------------------

def test_tables_have_n_per_cell_and_agree_with_rollouts(run):
    rollouts = _rollouts(run.out)
    assert sorted((o["model"], o["seed"]) for o in rollouts) == sorted((m, s) for m in (MEM, BASE) for s in SEEDS)
    assert all(o["n_steps"] == MAX_STEPS and o["decisions"] == MAX_STEPS // run.J for o in rollouts)
    assert all(o["actions_per_decision"] == run.J and o["compute_s_per_decision"] > 0 for o in rollouts)
    data = json.loads((run.out / "results.json").read_text())
    assert sorted(data["rollouts"], key=str) == sorted(outcome_rows(rollouts), key=str)
    for row in data["rows"]:
        mine = [o for o in rollouts if o["model"] == row["model"] and o["task"] == row["task"]]
        assert row["n"] == EPISODES == len(mine)
        assert row["sr"] == sum(o["success"] for o in mine) / len(mine)
    csv_lines = (run.out / "results.csv").read_text().splitlines()
    assert csv_lines[0].startswith("model,task,tmc,n,sr") and len(csv_lines) == 3
    md = (run.out / "results.md").read_text()
    assert f"| {TASK} | M(1) |" in md and md.count(f"(n={EPISODES})") == 2 and f"| {MEM} | {BASE} |" in md
    assert md.strip() in run.stdout  # replay prints the tables


def test_rerun_redoes_only_the_rollout_that_was_not_logged(run, cli, tmp_path):
    """As if replay had been killed after the last rollout's bag, halfway through its line in rollouts.jsonl:
    the rerun drops the cut line, redoes that rollout alone, rewriting its bag; the logged ones are neither
    rerun nor touched."""
    out = tmp_path / "eval"
    shutil.copytree(run.out, out)
    lines = (out / "rollouts.jsonl").read_text().splitlines()
    lost = json.loads(lines[-1])
    (out / "rollouts.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])
    stamps = {b: b.stat().st_mtime_ns for b in (out / "bags").rglob("*.mcap")}
    proc = cli("replay", run.mem, run.base, "--task", TASK, "-n", EPISODES, "--out", out, "--workers", 0,
               "--max-steps", MAX_STEPS)
    assert proc.returncode == 0, proc.stderr
    after = (out / "rollouts.jsonl").read_text().splitlines()
    assert after[:-1] == lines[:-1] and len(after) == len(lines)
    redo = json.loads(after[-1])
    assert (redo["model"], redo["seed"], redo["n_steps"]) == (lost["model"], lost["seed"], MAX_STEPS)
    changed = {b for b, t in stamps.items() if b.stat().st_mtime_ns != t}
    assert changed == {out / "bags" / lost["model"] / lost["bag"] / f"{lost['bag']}.mcap"}
    assert len(json.loads((out / "results.json").read_text())["rollouts"]) == len(lines)


def test_results_merges_replay_runs_into_the_same_tables(run, cli, user_error, tmp_path):
    """`dimwam results` over a replay dir writes the tables replay wrote; split into two runs, the same."""
    proc = cli("results", run.out, "--out", tmp_path / "one")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "one" / "results.md").read_text() == (run.out / "results.md").read_text()
    assert proc.stdout.strip() == (run.out / "results.md").read_text().strip()
    lines = (run.out / "rollouts.jsonl").read_text().splitlines(keepends=True)
    halves = [tmp_path / "a.jsonl", tmp_path / "b.jsonl"]
    halves[0].write_text("".join(lines[::2]))
    halves[1].write_text("".join(lines[1::2]))
    assert cli("results", *halves, "--out", tmp_path / "two").returncode == 0
    assert (tmp_path / "two" / "results.md").read_text() == (run.out / "results.md").read_text()
    halves[1].write_text("".join(lines[1::2]) + "garbage\n" + lines[0])
    user_error(cli("results", *halves, "--out", tmp_path / "three"), "b.jsonl, line", "not a rollout record")
    user_error(cli("results", tmp_path / "missing", "--out", tmp_path / "three"), "no rollouts.jsonl there")
    assert not (tmp_path / "three" / "rollouts.jsonl").exists()


# --- seeds and bad inputs --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def store_with_eval_seed(tmp_path_factory):
    """A training store that (wrongly) holds evaluation seed 1,000,000."""
    path = tmp_path_factory.mktemp("seeds") / "dataset.zarr"
    store = EpisodeStore.create(path, {"frame_stride": 4})
    store.append_episode({"action": np.zeros((8, 8), np.float32)}, {}, {"seed": EVAL_SEED_BASE, "success": True})
    return path


def test_check_seeds_refuses_training_seeds(store_with_eval_seed, tmp_path):
    cfg = {"run": {"datasets": [str(store_with_eval_seed), str(tmp_path / "moved_away.zarr")]}}
    with pytest.raises(DimwamError, match=r"seeds \[1000000\] were used for training"):
        check_seeds(cfg, [EVAL_SEED_BASE + 1, EVAL_SEED_BASE])
    check_seeds(cfg, [EVAL_SEED_BASE + 1])  # a store that moved away is skipped, not an error
    with pytest.raises(DimwamError, match="demonstration range"):
        check_seeds(cfg, [EVAL_SEED_BASE - 1])


def test_replay_refuses_a_seed_from_the_training_store(run, cli, user_error, store_with_eval_seed, tmp_path):
    ckpt = _copy_ckpt(run, "seeded")
    _edit_config(ckpt, lambda c: c["run"].update(datasets=[str(store_with_eval_seed)]))
    user_error(cli("replay", ckpt, "--task", TASK, "-n", 1, "--out", tmp_path / "o"), "were used for training")
    assert not (tmp_path / "o").exists()


def _replay(cli, ckpt, out, *extra, task=TASK, n=1):
    return cli("replay", ckpt, "--task", task, "-n", n, "--out", out, "--workers", 0, *extra)


def test_checkpoint_dir_without_weights(run, cli, user_error, tmp_path):
    empty = tmp_path / "ckpt"
    empty.mkdir()
    user_error(_replay(cli, empty, tmp_path / "o"), "is not a checkpoint", "dimwam train")
    assert not (tmp_path / "o").exists()
    ckpt = _copy_ckpt(run, "noweights")  # config.json alone is not enough either
    (ckpt / "weights.safetensors").unlink()
    with pytest.raises(DimwamError, match="is not a checkpoint"):
        check_checkpoint(ckpt, [TASK], False, None)


def test_checkpoint_from_a_newer_dimwam(run, cli, user_error, tmp_path):
    ckpt = _copy_ckpt(run, "newer")
    _edit_config(ckpt, lambda c: c.update(schema_version=c["schema_version"] + 1))
    user_error(_replay(cli, ckpt, tmp_path / "o"), "newer dimwam", "upgrade")


@pytest.mark.parametrize("extra, needle", [
    (("--episodes", "0"), "--episodes must be a positive number"),
    (("--max-steps", "0"), "--max-steps must be >= 1"),
    (("--noise-scale", "-0.5"), "--noise-scale must be >= 0"),
    (("--seed", "-1"), "must be >= 0"),
])
def test_bad_numbers(run, cli, user_error, tmp_path, extra, needle):
    proc = cli("replay", run.mem, "--task", TASK, "--out", tmp_path / "o", *(("-n", 1) if "--episodes" not in extra else ()),
               *extra)
    user_error(proc, needle)


def test_other_task_is_refused_unless_allowed_and_a_moved_encoder_is_named(run, cli, user_error, tmp_path):
    user_error(_replay(cli, run.mem, tmp_path / "o", task="press_button"), "not ['press_button']", "--allow-other-task")
    ckpt = _copy_ckpt(run, "moved_encoder")
    _edit_config(ckpt, lambda c: c["run"].update(encoder_path=str(tmp_path / "gone")))
    user_error(_replay(cli, ckpt, tmp_path / "o"), "encoder", "is missing", "--encoder")
    assert not (tmp_path / "o").exists()
    # both allowed: another task, with the encoder passed explicitly
    proc = _replay(cli, ckpt, tmp_path / "o", "--allow-other-task", "--encoder", run.data / "encoder",
                   "--max-steps", 8, "--no-bags", task="press_button")
    assert proc.returncode == 0, proc.stderr
    (o,) = _rollouts(tmp_path / "o")
    assert (o["task"], o["n_steps"], o["bag"]) == ("press_button", 8, None)


def test_replay_without_action_history_records_it(run, cli, tmp_path):
    proc = _replay(cli, run.mem, tmp_path / "o", "--max-steps", 8, "--no-bags", "--no-action-history")
    assert proc.returncode == 0, proc.stderr
    (o,) = _rollouts(tmp_path / "o")
    assert o["action_history"] is False and o["n_steps"] == 8


def test_gripper_is_executed_binary_by_default_and_continuous_on_request(run, cli, tmp_path):
    """The demonstrations command the gripper as -1 or +1; by default a rollout executes the sign of the predicted
    command (the /action topic shows what was executed), --continuous-gripper the value itself; each is recorded,
    and a log from before the option (no key) counts as continuous."""
    from pipeline.evaluate import ReplayJob, check_same_run

    grips = {}
    for flag in ("--binary-gripper", "--continuous-gripper"):
        out = tmp_path / flag.strip("-")
        proc = _replay(cli, run.base, out, "--max-steps", 8, flag)
        assert proc.returncode == 0, proc.stderr
        (o,) = _rollouts(out)
        assert o["binary_gripper"] is (flag == "--binary-gripper")
        grips[flag] = [a[-1] for a in _arrays(out / "bags" / BASE / f"{TASK}_{SEEDS[0]:07d}", "/action")]
    assert set(grips["--binary-gripper"]) <= {-1.0, 1.0}
    assert not set(grips["--continuous-gripper"]) <= {-1.0, 1.0}  # a 1-step debug model predicts in between
    old = {k: v for k, v in _rollouts(tmp_path / "continuous-gripper")[0].items() if k != "binary_gripper"}
    job = ReplayJob(old["checkpoint"], BASE, TASK, 0, None, None, None, old["skip_video"],
                    action_history=old["action_history"], binary_gripper=False)
    check_same_run([old], job, tmp_path)  # the same run: no error
    with pytest.raises(DimwamError, match="binary_gripper"):
        check_same_run([old], replace(job, binary_gripper=True), tmp_path)


def test_action_horizon_policy_executes_E_segments_and_logs_the_whole_chunk(run, cli, tmp_path):
    """A model trained with action horizon H = 4, executing E = 2 (16-action chunks, 8 executed): a decision every
    E J control steps, each logging the whole chunk in /prediction/action, of which the first E J are what /action
    shows executed (the gripper as its sign) and the rest are not."""
    H, E = 4, 2
    ck, out = tmp_path / "horizon", tmp_path / "eval"
    proc = cli("train", run.data, "--out", ck, "--preset", "debug", "--steps", 1,
               "--set", f"model.backbone.action_horizon={H}", "--set", f"model.flow.execute_segments={E}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    model = json.loads((ck / "config.json").read_text())["preset"]["model"]
    assert (model["backbone"]["action_horizon"], model["flow"]["execute_segments"]) == (H, E)
    proc = _replay(cli, ck, out, "--max-steps", MAX_STEPS)
    assert proc.returncode == 0, proc.stderr[-3000:]
    bag = out / "bags" / "horizon" / f"{TASK}_{SEEDS[0]:07d}"
    chunks, executed = _arrays(bag, "/prediction/action"), np.stack(_arrays(bag, "/action"))
    n = E * run.J
    assert len(chunks) == -(-MAX_STEPS // n) and all(c.shape == (H * run.J, 8) for c in chunks)
    assert executed.shape == (MAX_STEPS, 8)
    for d, c in enumerate(chunks):
        ran = executed[d * n:(d + 1) * n]
        assert np.allclose(ran[:, :-1], c[:len(ran), :-1], atol=1e-5) and (ran[:, -1] == np.sign(c[:len(ran), -1])).all()
    assert not np.allclose(executed[n:2 * n, :-1], chunks[0][n:2 * n, :-1], atol=1e-3)  # the chunk's tail never ran


def test_one_out_builds_the_suite_table_and_refuses_mixed_runs(run, cli, user_error, tmp_path):
    """Replays of same-named models on another task into one OUT extend its tables (paper Table II: tasks as
    rows); a different checkpoint or sampling setting under a name already in OUT is refused, OUT untouched."""
    out = tmp_path / "eval"
    shutil.copytree(run.out, out)
    proc = _replay(cli, run.mem, out, "--allow-other-task", "--max-steps", 8, "--no-bags", task="press_button")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert {(r["model"], r["task"]) for r in rows} >= {(MEM, TASK), (MEM, "press_button")}
    md = (out / "results.md").read_text()
    assert f"| {TASK} |" in md and "| press_button |" in md
    before = (out / "rollouts.jsonl").read_text()
    other = run.root / "elsewhere" / MEM  # same name, another checkpoint
    shutil.copytree(run.mem, other)
    user_error(_replay(cli, other, out, "--max-steps", MAX_STEPS), "another checkpoint", "another --out")
    user_error(_replay(cli, run.mem, out, "--max-steps", MAX_STEPS, "--noise-scale", "0.5"), "noise_scale = 1.0")
    user_error(_replay(cli, run.mem, out, "--max-steps", MAX_STEPS, "--no-action-history"), "action_history = True")
    user_error(cli("replay", run.mem, other, "--task", TASK, "-n", 1, "--out", tmp_path / "o2"), "names must differ")
    assert (out / "rollouts.jsonl").read_text() == before


# --- analyze ---------------------------------------------------------------------------------------------

def _png(path: Path) -> tuple:
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return mpimg.imread(path).shape


def test_analyze_writes_the_three_figures_and_notes_the_baseline(run, cli, tmp_path):
    out = tmp_path / "eval"
    shutil.copytree(run.out, out)
    proc = cli("analyze", out)
    assert proc.returncode == 0, proc.stderr
    figs = out / "figures"
    stem = f"{MEM}_{TASK}_{SEEDS[0]}"  # no success: the first seed
    want = [figs / "success.png", figs / f"events_{stem}.png", figs / f"pca_{stem}.png"]
    assert proc.stdout.split() == [str(p) for p in want]
    assert sorted(figs.iterdir()) == sorted(want)  # nothing for the baseline, no temp files
    assert all(len(_png(p)) == 3 for p in want)
    assert re.search(rf"note: model {BASE}: .*no /memory topics", proc.stderr)
    assert "Traceback" not in proc.stderr


def test_analyze_bag_option_picks_the_rollout(run, tmp_path):
    out = tmp_path / "eval"
    shutil.copytree(run.out, out)
    written, notes = run_analysis(out, [_bag(SimpleNamespace(out=out), MEM, SEEDS[1]), _bag(SimpleNamespace(out=out), BASE)])
    assert [p.name for p in written] == ["success.png", f"events_{MEM}_{TASK}_{SEEDS[1]}.png",
                                         f"pca_{MEM}_{TASK}_{SEEDS[1]}.png"]
    assert len(notes) == 1 and BASE in notes[0]


def test_chosen_rollouts_prefer_success_then_the_lowest_seed(run, monkeypatch):
    bags = rollout_bags(run.out)
    assert len(bags) == 2 * EPISODES
    assert choose_rollouts(bags) == [_bag(run, MEM), _bag(run, BASE)]  # all failed: lowest seed per model
    fake = {  # (model, task, seed) -> success, read through a stand-in for the bag reader
        Path(f"/b/{m}/{t}_{s}"): {"model": m, "task": t, "seed": s, "success": ok}
        for m, t, s, ok in [("a", "x", 3, False), ("a", "x", 1, False), ("a", "x", 7, True), ("a", "x", 5, True),
                            ("a", "y", 9, False), ("b", "x", 2, True)]}
    monkeypatch.setattr("pipeline.analysis.BagReader", lambda p: SimpleNamespace(metadata=fake[Path(p)]))
    assert choose_rollouts(list(fake)) == [Path("/b/a/x_5"), Path("/b/a/y_9"), Path("/b/b/x_2")]


def test_read_trace_matches_the_bag(run):
    trace = read_trace(_bag(run, MEM))
    K, N = run.memory["banks"], run.memory["slots"]
    T = MAX_STEPS // run.J
    assert trace.time.shape == trace.mass.shape == trace.valid.shape == (T, K, N)
    assert trace.steps.tolist() == list(range(0, MAX_STEPS, run.J)) and trace.J == run.J
    assert trace.meta["actions_per_segment"] == run.J == trace.decision_steps  # one segment per decision here
    assert np.array_equal(trace.tokens, _arrays(_bag(run, MEM), "/memory/tokens")[-1])
    assert np.array_equal(trace.mass[:, 1], np.stack(_arrays(_bag(run, MEM), "/memory/bank_1/mass")))
    assert trace.stages and trace.stages[-1][1] == "end:failure"
    assert read_trace(_bag(run, BASE)) is None


def test_token_pca_recovers_the_principal_axes():
    rng = np.random.default_rng(0)
    K, N, D = 3, 5, 16
    axes = np.linalg.qr(rng.normal(size=(D, 2)))[0].T  # (2, D) orthonormal
    scores = rng.normal(size=(K, N, 2)) * np.array([5.0, 1.0])
    tokens = scores @ axes + 0.01 * rng.normal(size=(K, N, D)) + 3.0  # (K, N, D), offset: PCA must centre
    valid = np.ones((K, N), bool)
    valid[1, 2] = False
    coords, bank, ratio = token_pca(tokens, valid)
    assert coords.shape == (K * N - 1, 2) and bank.tolist() == [0] * N + [1] * (N - 1) + [2] * N
    assert ratio[0] > ratio[1] > 0.9 * (1 - ratio[0]) and ratio.sum() <= 1
    x = tokens[valid] - tokens[valid].mean(0)
    eig = np.linalg.eigvalsh(np.cov(x.T, bias=True))[::-1]
    assert coords.var(0) == pytest.approx(eig[:2], rel=1e-6)  # the projections carry the top eigenvalues
    assert abs(np.corrcoef(coords[:, 0], scores[valid][:, 0])[0, 1]) > 0.99
    flat = np.repeat(tokens[:1, :1], 4, axis=1)  # (1, 4, D) identical tokens: zero variance, no NaN
    assert np.all(token_pca(flat, np.ones((1, 4), bool))[0] == 0)
    one = np.zeros((K, N), bool)
    one[0, 0] = True
    with pytest.raises(ValueError, match="at least 2"):
        token_pca(tokens, one)


def test_analyze_errors(run, cli, user_error, tmp_path):
    user_error(cli("analyze", run.data), "is not a replay dir", "dimwam replay")
    with pytest.raises(DimwamError, match="does not exist"):
        run_analysis(tmp_path / "nothing")
    out = tmp_path / "no_bags"
    out.mkdir()
    shutil.copy(run.out / "results.json", out)
    with pytest.raises(DimwamError, match="no rollout bags .*--no-bags"):
        run_analysis(out)
    with pytest.raises(DimwamError, match="not a rosbag2 directory"):
        run_analysis(run.out, [run.data])


# --- the Foxglove layout ---------------------------------------------------------------------------------

LAYOUT = ROOT / "foxglove" / "dimwam_layout.json"
_STEP = re.compile(r"\.([A-Za-z_]\w*)|\[(\d+|:)\]")


def _placed(node) -> list[str]:
    return [node] if isinstance(node, str) else _placed(node["first"]) + _placed(node["second"])


def _paths(panel_id: str, cfg: dict) -> list[str]:
    kind = panel_id.split("!")[0]
    if kind == "Image":
        return [cfg["imageMode"]["imageTopic"]]
    if kind in ("Plot", "StateTransitions"):
        return [p["value"] for p in cfg["paths"]]
    if kind == "RawMessages":
        return [cfg["topicPath"]]
    raise AssertionError(f"a panel type the test does not know: {panel_id}")


def _resolve(msg, fields: str):
    """Follow `.field`, `[i]` and `[:]` of a Foxglove message path on a deserialised message."""
    values = [msg]
    for name, index in _STEP.findall(fields):
        if name:
            values = [getattr(v, name) for v in values]
        elif index == ":":
            values = [x for v in values for x in v]
        else:
            values = [v[int(index)] for v in values]
    return values


def test_foxglove_layout_is_complete_and_every_path_resolves(run):
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"} <= set(layout)
    placed = _placed(layout["layout"])
    assert sorted(placed) == sorted(layout["configById"]) and len(set(placed)) == len(placed)
    bags = [_bag(run, MEM), *find_bags(run.data / "bags")]  # a rollout and a demonstration
    first: dict[str, object] = {}
    for b in bags:
        r = BagReader(b)
        for topic, _, msg in r.messages([t for t in r.topics if t not in first]):
            first.setdefault(topic, msg)
    kinds = {"Image": set()}
    for pid, cfg in layout["configById"].items():
        assert cfg.get("foxglovePanelTitle"), pid
        for path in _paths(pid, cfg):
            topic, fields = re.match(r"^(/[^.\[]+)(.*)$", path).groups()
            assert topic in first, f"{pid}: {topic} is in no rollout or demonstration bag"
            values = _resolve(first[topic], fields)
            assert values, f"{pid}: {path} resolves to nothing"
            if pid.startswith(("Plot", "StateTransitions")):
                assert fields and all(isinstance(v, (int, float, str, np.number)) for v in values), path
            if pid.startswith("Image"):
                assert first[topic].__msgtype__ == "sensor_msgs/msg/CompressedImage"
                kinds["Image"].add(topic)
    assert kinds["Image"] == {f"/{p}/{c}/image/compressed" for p in ("camera", "prediction") for c in ("head", "front")}
    plotted = {p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])}
    assert {f"/joint_states.position[{i}]" for i in range(7)} <= plotted and "/task/stage_index.data" in plotted
    assert any(p.startswith("/memory/bank_0/") for p in plotted) and any(p.startswith("/progress") for p in plotted)


def test_model_defaults_follow_the_training_objective(tmp_path):
    """Unset --skip-video / --action-history resolve per checkpoint from how it was trained."""
    from pipeline.evaluate import model_defaults

    def ckpt(name, **objective):
        d = tmp_path / name
        d.mkdir()
        (d / "weights.safetensors").write_bytes(b"")
        (d / "config.json").write_text(json.dumps({"preset": {"model": {"objective": objective}}}))
        return d

    old = ckpt("old")  # written before these options existed
    assert model_defaults(old, None, None) == (False, True)
    policy = ckpt("policy", skip_video_prob=1.0, action_history_dropout=1.0)
    assert model_defaults(policy, None, None) == (True, False)
    assert model_defaults(policy, False, True) == (False, True)  # given values win
    assert model_defaults(ckpt("half", skip_video_prob=0.5, action_history_dropout=0.5), None, None) == (False, True)


# --- docs/suite.sh: the experiment's script ------------------------------------------------------------------

def _suite(run, tmp_path, **env):
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    if not (data / "pbb").exists():
        (data / "pbb").symlink_to(run.data)  # suite.sh reads put_back_block from DATA/pbb
    shim = tmp_path / "bin" / "dimwam"  # the CLI as conftest runs it, whatever is on PATH (suite.sh cds to ROOT)
    if not shim.exists():
        shim.parent.mkdir()
        shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m stages "$@"\n')
        shim.chmod(0o755)
    env = {"PATH": f"{shim.parent}{os.pathsep}{os.environ['PATH']}", "DATA": str(data),
           "CKPT": str(tmp_path / "ckpt"), "OUT": str(tmp_path / "eval"), "LOGS": str(tmp_path / "logs"),
           "PRESET": "debug", "SET": "train.steps=1", "EPISODES": "1", "WORKERS": "0", "REPLAY_ARGS": "--max-steps 8",
           "PREP": "0", **env}  # DATA/pbb is the fixture's dataset: not to be collected into
    return subprocess.run(["bash", str(ROOT / "docs" / "suite.sh"), TASK], capture_output=True, text=True,
                          timeout=600, env={**os.environ, **env})


@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_suite_script_trains_every_model_and_tabulates_them(run, tmp_path):
    """MODELS picks configurations of the one implementation (the Table IV ablation among them); a rerun keeps
    the finished trainings and rollouts."""
    models = ["lingbot-va", "bc", "4x8", "8x12-noprog"]
    proc = _suite(run, tmp_path, MODELS=" ".join(models))
    assert proc.returncode == 0, proc.stderr[-3000:]
    memory = {m: json.loads((tmp_path / "ckpt" / TASK / m / "config.json").read_text())["preset"]["model"]
              for m in models}
    assert memory["lingbot-va"]["memory"] is None
    assert (memory["4x8"]["memory"]["banks"], memory["4x8"]["memory"]["slots"]) == (4, 8)
    assert memory["8x12-noprog"]["memory"] is not None and memory["8x12-noprog"]["progress_head"] is False
    assert memory["bc"]["bc"] is not None and memory["bc"]["memory"] is None and memory["lingbot-va"]["bc"] is None
    table = (tmp_path / "eval" / "results.md").read_text()
    assert all(f" {m} " in table.splitlines()[2] for m in models), table
    logged = (tmp_path / "eval" / "rollouts.jsonl").read_text()
    assert sorted(json.loads(x)["model"] for x in logged.splitlines()) == sorted(models)
    handed = (tmp_path / "eval-handover" / "rollouts.jsonl").read_text()  # HANDOVER_OUT's default, beside OUT
    assert sorted((json.loads(x)["model"], json.loads(x)["handover"]) for x in handed.splitlines()) == \
        sorted((m, "decision") for m in models)
    log = tmp_path / "logs" / f"suite_train_{TASK}_lingbot-va.log"
    with log.open("a") as f:
        f.write("train:  50%|#####     | 1/2 [00:01<00:01]")  # as a killed training leaves its last bar line
    again = _suite(run, tmp_path, MODELS=" ".join(models))
    assert again.returncode == 0, again.stderr[-3000:]
    assert (tmp_path / "eval" / "rollouts.jsonl").read_text() == logged
    assert (tmp_path / "eval-handover" / "rollouts.jsonl").read_text() == handed
    log = log.read_text()
    assert log.count("== ") == 2 and "--preset debug/lingbot-va" in log  # a rerun appends to the logs, the first run's kept
    assert [x[:3] for x in log.splitlines() if "== " in x] == ["== "] * 2  # each header on a line of its own


def _stand_in_suite(tmp_path, script, **base):
    """docs/suite.sh beside a stand-in `dimwam` (the bash `script`, which may log to $EVENTS): a function
    run(*tasks, **env) -> (the finished process, the lines its stand-in logged), each run with a fresh events file
    (tmp_path/events0, events1, ...); `base` and then `env` are the run's variables."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "dimwam").write_text("#!/bin/bash\n" + script)
    (bin_ / "dimwam").chmod(0o755)

    def run(*tasks, **env):
        events = tmp_path / f"events{len(list(tmp_path.glob('events*')))}"
        env = {**os.environ, "PATH": f"{bin_}{os.pathsep}{os.environ['PATH']}", "LOGS": str(tmp_path / "logs"),
               "EVENTS": str(events), "DATA": str(tmp_path / "data"), "CKPT": str(tmp_path / "ckpt"), **base, **env}
        proc = subprocess.run(["bash", str(ROOT / "docs" / "suite.sh"), *tasks], capture_output=True, text=True,
                              timeout=120, env=env)
        return proc, events.read_text().splitlines() if events.exists() else []
    return run


def test_suite_script_refuses_an_unknown_model(run, tmp_path):
    proc = _suite(run, tmp_path, MODELS="dimwam 2x2")
    assert proc.returncode == 2 and "unknown model '2x2'" in proc.stderr
    assert not (tmp_path / "ckpt").exists()  # nothing was started


def test_suite_script_keeps_both_cores_busy_across_tasks(tmp_path):
    """The pool of JOBS trainings spans the tasks: the next task's training starts when a core frees up, not when
    the slower training of the task before ends; each task's replay starts once its own trainings are done, then
    its handover replay (none with HANDOVER empty), one replay at a time, ahead of the trainings (TRAIN_NICE). A
    failed training skips only its task's replay and fails the run. A stand-in `dimwam` (train sleeps by model,
    replay sleeps) logs when each command starts and ends."""
    script = (
        'now() { python3 -c "import time; print(time.monotonic())"; }\n'
        'name=$1:$(basename "$(dirname "$4")")/$(basename "$4")\n'
        'if [ "$1" = replay ]; then kind=replay; case " $* " in *" --handover "*) kind=handover ;; esac\n'
        '  while [ "$1" != --task ]; do shift; done; name=$kind:$2; fi\n'
        'echo "$name start $(now)" >> "$EVENTS"\necho "$name $(nice)" >> "$EVENTS.nice"\n'
        'case $name in *lingbot-va) sleep 0.5 ;; train:*) sleep 2 ;; replay:*|handover:*) sleep 1 ;; esac\n'
        'echo "$name end $(now)" >> "$EVENTS"\n'
        '[ -n "$FAIL" ] && [ "$name" = "train:$FAIL" ] && exit 5\nexit 0\n')
    run = _stand_in_suite(tmp_path, script, PREP="0")

    def suite(*tasks, **env):
        proc, lines = run(*tasks, **env)
        return proc, {(name, what): float(t) for name, what, t in map(str.split, lines)}

    proc, t = suite("put_back_block", "swap_blocks")
    assert proc.returncode == 0, proc.stderr
    a, b = "put_back_block", "swap_blocks"
    assert t["train:" + b + "/lingbot-va", "start"] < t["train:" + a + "/dimwam", "end"]  # no barrier between tasks
    assert t["replay:" + a, "start"] >= t["train:" + a + "/dimwam", "end"]  # a task's rollouts after its trainings
    assert t["replay:" + a, "start"] < t["train:" + b + "/dimwam", "end"]  # ... beside the next task's training
    spans = sorted((t[k + x, "start"], t[k + x, "end"]) for x in (a, b) for k in ("replay:", "handover:"))
    assert all(one[1] <= two[0] for one, two in zip(spans, spans[1:]))  # one replay at a time
    assert all(t["handover:" + x, "start"] >= t["replay:" + x, "end"] for x in (a, b))  # a task's handover after its full
    nice = dict(line.split() for line in (tmp_path / "events0.nice").read_text().splitlines())
    base = int(nice["replay:" + a])  # the rollouts keep the caller's niceness, the trainings yield to them
    want = min(base + 10, 19) - base  # nice caps at 19: a test run under `nice -n 15` sees trainings 4 above it
    assert {k: int(v) - base for k, v in nice.items() if k.startswith("train:")} == \
        {f"train:{x}/{m}": want for x in (a, b) for m in ("lingbot-va", "dimwam")}
    proc, t = suite(a, HANDOVER="")
    assert proc.returncode == 0 and ("replay:" + a, "end") in t and ("handover:" + a, "start") not in t, proc.stderr
    proc, t = suite(a, b, FAIL=f"{a}/dimwam")
    assert proc.returncode == 1 and f"a training of {a} failed (exit 5)" in proc.stderr
    assert ("handover:" + b, "end") in t and ("replay:" + a, "start") not in t and ("handover:" + a, "start") not in t


def test_suite_script_makes_the_datasets_first(tmp_path):
    """PREP (the default): before any training, put_back_block's dataset (DATA/pbb, which fits the shared encoder),
    then each other task's, encoded with that encoder; collections resumed (a rerun continues or does nothing). A
    failed dataset stops the run before its trainings. PREP=0 touches no dataset. A stand-in `dimwam` logs its
    commands."""
    run = _stand_in_suite(tmp_path, 'echo "$*" >> "$EVENTS"\n[ "$1 $3" = "collect $FAIL" ] && exit 3\nexit 0\n',
                          MODELS="lingbot-va", HANDOVER="", WORKERS="1")
    data = tmp_path / "data"

    def suite(**env):
        return run("swap_blocks", "put_back_block", **env)

    proc, lines = suite(DEMOS="7")
    assert proc.returncode == 0, proc.stderr
    pbb, sb = data / "pbb", data / "swap_blocks"
    assert lines[:4] == [
        f"collect --task put_back_block --episodes 50 --balance --workers 1 --out {pbb} --resume",
        f"encode {pbb} --preset default",
        f"collect --task swap_blocks --episodes 7 --balance --workers 1 --out {sb} --resume",
        f"encode {sb} --preset default --encoder {pbb}/encoder"]
    assert [x.split()[:2] for x in lines[4:6]] == [["train", str(sb)], ["train", str(pbb)]]  # then the trainings
    assert not any(x.startswith(("collect", "encode")) for x in lines[4:])  # put_back_block's dataset made once
    proc, lines = suite(PREP="0")
    assert proc.returncode == 0 and not any(x.startswith(("collect", "encode")) for x in lines), lines
    proc, lines = suite(FAIL="swap_blocks")
    assert proc.returncode == 1 and "the dataset of swap_blocks failed" in proc.stderr
    assert not any(x.startswith("train") for x in lines) and not lines[-1].startswith("encode")


@pytest.mark.slow  # the default tier's time budget (~10 min on 2 cores)
def test_decision_choice_diagnostic_on_held_out_demonstrations(run, cli, tmp_path):
    """diagnostics/decision_choice.py on the module's checkpoints: a held-out demonstration (seed 1) is scored against
    the training one (seed 0); with one reference value every row is right exactly when the values agree. A
    held-out set sharing the training seeds is refused."""
    held = tmp_path / "held"
    for args in (("collect", "--task", TASK, "-n", 1, "--seed", 1, "--out", held, "--workers", 0, "--image-size", 32),
                 ("encode", held, "--encoder", run.data / "encoder")):
        proc = cli(*args)
        assert proc.returncode == 0, proc.stderr[-3000:]

    def diagnostic(*args):
        return subprocess.run([sys.executable, str(ROOT / "diagnostics" / "decision_choice.py"), *map(str, args)],
                              capture_output=True, text=True, timeout=600, cwd=ROOT)

    proc = diagnostic(run.data, held, run.mem, run.base, "--segments", 2, "--draws", 2)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [r.split(" | ") for r in proc.stdout.splitlines() if r.startswith("| ")][1:]  # after the header
    assert [r[0] for r in rows] == ["| demonstrations (ceiling)", *(f"| {ck} (draw {d})" for ck in (run.mem, run.base)
                                                                     for d in (0, 1))]
    values = [EpisodeStore.open(d / "dataset.zarr").infos()[0]["value"] for d in (run.data, held)]
    assert all((r[2], r[3]) == ("1", str(int(values[0] == values[1]))) for r in rows), proc.stdout
    again = diagnostic(run.data, run.data, run.mem)
    assert again.returncode != 0 and "shares seeds [0]" in again.stderr


# --- handover evaluation (issue 23) --------------------------------------------------------------------------

def _handover_rollout(run, ckpt, point="decision", extra_segments=2):
    """One in-process handover rollout of `ckpt` on the first held-out seed, stopped `extra_segments` after the
    handover, beside the expert's own demonstration of the seed: (driver, rollout, demonstration, model, encoder)."""
    from pipeline.artifacts import load_encoder
    from pipeline.episode import ExpertDriver, run_episode
    from pipeline.handover import Handover, HandoverDriver
    from pipeline.policy import PolicyDriver
    from pipeline.tasks import make_task
    from pipeline.tasks.base import EnvConfig
    from pipeline.training import load_model

    model, _, info, _ = load_model(ckpt)
    encoder = load_encoder(Path(info.encoder_path))
    env = make_task(TASK, EnvConfig.from_dict(info.env_config))
    demo = run_episode(env, SEEDS[0], ExpertDriver())
    decision = demo.info["decision_step"]
    driver = HandoverDriver(PolicyDriver(model, encoder, env.instruction, seed=SEEDS[0]), Handover.parse(point))
    rec = run_episode(env, SEEDS[0], driver, max_steps=decision + (extra_segments + 1) * run.J)
    return driver, rec, demo, model, encoder


def test_handover_prefix_is_the_experts_and_the_memory_is_what_observe_builds(run, one_thread):
    import torch

    driver, rec, demo, model, encoder = _handover_rollout(run, run.mem)
    d, h = demo.info["decision_step"], driver.handover_step
    assert h is not None and h % run.J == 0 and d <= h < d + run.J, (d, h)
    assert [h, "handover"] in rec.info["events"] and [d, "decision"] in rec.info["events"]
    # before the decision: the expert's actions and the frames it saw, exactly; until the boundary: its last action
    np.testing.assert_array_equal(rec.steps["action"][:d], demo.steps["action"][:d].astype(np.float32))
    assert (rec.steps["action"][d:h] == rec.steps["action"][d - 1]).all()
    stride = rec.frames["frame_step"][1] - rec.frames["frame_step"][0]
    k = d // stride + 1  # frames rendered at steps <= d
    for cam in ("image_head", "image_front"):
        np.testing.assert_array_equal(rec.frames[cam][:k], demo.frames[cam][:k])
    # after the handover the policy acts: not the expert's held action
    assert not (rec.steps["action"][h:] == rec.steps["action"][h - 1]).all()
    # the memory at the handover is the one `observe` builds from the same frames and executed actions
    stream = model.stream(demo.info["instruction"], batch=1)
    cams = [c.removeprefix("image_") for c in ("image_head", "image_front")]
    for t in range(0, h + 1, run.J):
        obs = np.stack([rec.frames[f"image_{c}"][t // stride] for c in cams])[None]
        done = torch.from_numpy(rec.steps["action"][t - run.J:t][None]) if t else None
        stream.observe(encoder.encode(torch.from_numpy(obs)), done)
    want, got = stream.memory, driver.memory_at_handover
    for field in ("tokens", "time", "mass", "valid"):
        assert torch.equal(getattr(want, field), getattr(got, field)), field
    assert int(got.valid.sum()) > 0


@pytest.mark.slow  # the default tier's CLI handover test runs the memory-free baseline too
def test_handover_works_for_a_memory_free_model(run, one_thread):
    driver, rec, _, _, _ = _handover_rollout(run, run.base, extra_segments=1)
    assert driver.handover_step is not None and driver.memory_at_handover is None
    assert rec.info["n_steps"] > driver.handover_step


def test_handover_points_are_checked_in_one_line(run, cli, user_error, tmp_path):
    from pipeline.handover import Handover

    for bad, needle in (("later", "--handover 'later'"), ("stage:0", "stage:N"), ("stage:3", "has 3 stages")):
        user_error(cli("replay", run.base, "--task", TASK, "-n", 1, "--out", tmp_path / "x", "--workers", 0,
                       "--handover", bad), needle)
    no_decision = type("NoDecision", (), {"name": "no_decision", "has_decision": False, "stage_names": ("a", "b")})
    with pytest.raises(DimwamError, match="no_decision has no decision event.*stage:N"):
        Handover.parse("decision").check_task(no_decision)
    Handover.parse("stage:1").check_task(no_decision)
    assert not (tmp_path / "x").exists()


def test_handover_run_is_recorded_bagged_and_tabulated_apart(run, cli, tmp_path):
    out = tmp_path / "eval"
    shutil.copytree(run.out, out)  # the module's full-task rollouts of both models, 40 steps each
    full = _rollouts(out)
    proc = cli("replay", run.base, "--task", TASK, "-n", 1, "--out", out, "--workers", 0, "--handover", "decision",
               "--max-steps", 300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    recs = _rollouts(out)
    assert recs[:len(full)] == full  # the full-task rollouts of the same seed are kept, not replaced
    (new,) = recs[len(full):]
    assert new["handover"] == "decision" and new["seed"] == SEEDS[0] and new["model"] == BASE
    assert new["handover_step"] % run.J == 0 and new["handover_step"] >= new["decision_step"]
    bag = out / "bags" / f"{BASE}@handover-decision" / f"{TASK}_{SEEDS[0]:07d}"
    reader = BagReader(bag)
    events = [(t, m.data) for _, t, m in reader.messages(["/task/event"])]
    assert [e for _, e in events].count("handover") == 1 and "decision" in [e for _, e in events]
    # the model's topics start at frame 0, as in a full rollout: it predicted while it watched
    first = min(t for _, t, _ in reader.messages(["/prediction/action"]))
    assert first == 1 and reader.metadata["handover"] == "decision"
    md = (out / "results.md").read_text()
    assert md.index("## Full-task success rate") < md.index("## Handover")
    rows = json.loads((out / "results.json").read_text())["rows"]
    base_rows = sorted((r["handover"] or "", r["n"]) for r in rows if r["model"] == BASE)
    assert base_rows == [("", 1), ("decision", 1)]  # this run's seeds: the full rollout of seed 0 and the handover
    # resuming does nothing; `dimwam results` over the dir keeps both apart as well
    assert cli("replay", run.base, "--task", TASK, "-n", 1, "--out", out, "--workers", 0, "--handover", "decision",
               "--max-steps", 300).returncode == 0
    assert len(_rollouts(out)) == len(recs)
    proc = cli("results", out, "--out", tmp_path / "merged")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| lingbot | put_back_block | decision | 1 | 1 |" in (tmp_path / "merged" / "results.md").read_text()
    # --handover keeps one kind: the handover runs alone, or (none) the full-task ones
    for point, want in (("decision", {"decision"}), ("none", {None})):
        proc = cli("results", out, "--handover", point, "--out", tmp_path / point)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert {r.get("handover") for r in _rollouts(tmp_path / point)} == want
    assert "## Full-task" not in (tmp_path / "decision" / "results.md").read_text()
