"""End-to-end tests of the external-policy protocol, `dimwam replay --policy module:factory` (issue 25;
docs/external_policy.md, pipeline/external.py).

- the shipped example (docs/examples/replay_demo.py, the expert's demonstration played back) succeeds on
  observe_and_pick_up (the shortest demonstration, ~210 steps) in the debug preset's env, through the same
  rollout, bag and results machinery as checkpoints: its row in results.md, its record in rollouts.jsonl, its
  bag with the demonstration topics and /prediction/action and no memory topics; in a spawned worker, too,
  where only the spec travels;
- a probe policy records what it was given: task_info's keys, obs keys, shapes and dtypes, the step of each
  call for k = 3 with frame stride 2, and `frame_step` (the staleness of the images), in the env of a
  `--dataset`; its logged arrays land in the bag as /policy/<name>; a rerun resumes, and another policy or env
  under its name in that OUT is refused;
- bad inputs are one `error:` line and a non-zero exit: unknown module, missing factory, a factory that
  raises, act returning the wrong shape, k = 0, NaN, or a non-array, checkpoint options without a checkpoint,
  --dataset with --preset, --name count;
- slow: a dimwam checkpoint and an external policy in one command share one results table.

Most runs are in-process (`stages.cli.main`, the same one-line error handling as the console script) so that
torch and robosuite are imported once; a few fail-fast cases run the real CLI as a subprocess.
"""
from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.bag import BagReader, decode_array
from pipeline.errors import DimwamError
from pipeline.external import check_actions
from pipeline.seeds import EVAL_SEED_BASE

from conftest import ROOT

TASK = "observe_and_pick_up"  # the shortest demonstration: ~210 steps to success
EXAMPLES = ROOT / "docs" / "examples"
DEMO_TOPICS = ("/camera/head/image/compressed", "/camera/front/image/compressed", "/joint_states", "/tf",
               "/action", "/task/stage", "/task/stage_index", "/episode/info")


def run_main(*args) -> SimpleNamespace:
    """`dimwam ARGS` in this process, through the console script's entry point (one-line errors, exit code)."""
    import contextlib
    import io

    from stages.cli import main

    argv, out, err = sys.argv, io.StringIO(), io.StringIO()
    sys.argv = ["dimwam", *map(str, args)]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
        code = 0
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else 1
    finally:
        sys.argv = argv
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def dimwam(capsys, *args) -> SimpleNamespace:
    capsys.readouterr()
    with capsys.disabled():
        return run_main(*args)


def policy_module(tmp_path, monkeypatch, name: str, body: str) -> str:
    """Write module `name` into tmp_path and make that the working directory (where --policy looks first)."""
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(body))
    monkeypatch.chdir(tmp_path)
    return name


def _rollouts(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "rollouts.jsonl").read_text().splitlines() if line]


# --- the example policy, end to end ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The shipped example, one rollout to success, run from docs/examples/. Its own assertions (image shapes,
    the arm where the demonstration had it at every call) run inside; a failing one would be an error line."""
    import os

    out = tmp_path_factory.mktemp("external") / "eval"
    cwd = os.getcwd()
    os.chdir(EXAMPLES)
    try:
        proc = run_main("replay", "--policy", "replay_demo:make_policy", "--task", TASK, "-n", 1, "--out", out,
                        "--workers", 0, "--preset", "debug")
    finally:
        os.chdir(cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return SimpleNamespace(out=out, stdout=proc.stdout)


def test_example_policy_succeeds_and_is_tabulated_like_a_checkpoint(demo_run):
    (rec,) = _rollouts(demo_run.out)
    assert rec["model"] == "replay_demo" and rec["policy"] == "replay_demo:make_policy" and rec["checkpoint"] is None
    assert rec["seed"] == EVAL_SEED_BASE and rec["success"] and rec["stages_done"] == rec["n_stages"]
    assert rec["env_config"]["image_size"] == 32  # the debug preset's data contract
    assert rec["actions_per_decision"] == rec["env_config"]["frame_stride"]  # one chunk per rendered frame
    assert rec["decisions"] == -(-rec["n_steps"] // rec["env_config"]["frame_stride"])
    row = next(ln for ln in (demo_run.out / "results.md").read_text().splitlines() if ln.startswith("| replay_demo"))
    assert f"| {TASK} | 1 | 100.0" in row, row
    table = json.loads((demo_run.out / "results.json").read_text())
    assert "replay_demo" in json.dumps(table)
    assert "| replay_demo |" in demo_run.stdout


def test_example_policy_bag_has_what_it_returned_and_no_memory(demo_run):
    bag = demo_run.out / "bags" / "replay_demo" / f"{TASK}_{EVAL_SEED_BASE:07d}"
    r = BagReader(bag)
    assert set(DEMO_TOPICS) | {"/prediction/action"} <= set(r.topics)
    assert not any(t.startswith(("/memory", "/progress", "/prediction/head", "/prediction/front")) for t in r.topics)
    chunks = [decode_array(m) for _, _, m in r.messages(["/prediction/action"])]
    executed = np.stack([decode_array(m)[0] for _, _, m in r.messages(["/action"])])
    assert all(c.shape == (4, 8) for c, _ in chunks[:-1]) and chunks[0][1][-1] == "gripper"
    np.testing.assert_allclose(np.concatenate([c for c, _ in chunks])[:len(executed)], executed)


HOLD = """
    import numpy as np

    class Hold:
        def act(self, obs):
            return np.concatenate([obs["joint_pos"], [-1.0]])[None]  # k = 1

    def make(task_info):
        assert task_info["handover"] == "decision"
        return Hold()
"""


def test_the_spec_travels_to_a_spawned_worker_with_a_handover(capsys, tmp_path, monkeypatch):
    """Only the spec and the working directory reach the worker; the expert drives to the decision (step 148 on
    this seed), then the policy."""
    mod = policy_module(tmp_path, monkeypatch, "hold_in_worker", HOLD)
    out = tmp_path / "eval"
    proc = dimwam(capsys, "replay", "--policy", f"{mod}:make", "--name", "hold", "--task", TASK, "-n", 1,
                  "--out", out, "--workers", 1, "--preset", "debug", "--handover", "decision", "--max-steps", 156)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (rec,) = _rollouts(out)
    assert rec["model"] == "hold" and rec["handover"] == "decision" and not rec["success"]
    assert rec["decisions"] == rec["n_steps"] == 156  # k = 1: asked every step, also while watching the expert
    assert rec["handover_step"] is not None and rec["handover_step"] % rec["env_config"]["frame_stride"] == 0
    assert (out / "bags" / "hold@handover-decision" / f"{TASK}_{EVAL_SEED_BASE:07d}").is_dir()


# --- the protocol: what a policy is given, and when -----------------------------------------------------

PROBE = """
    import numpy as np
    SEEN, INFO = [], []

    class Probe:
        def act(self, obs):
            SEEN.append(obs)
            a = np.concatenate([obs["joint_pos"], [-1.0]])
            return {"actions": np.tile(a, (3, 1)), "log": {"value": [obs["step"]], "mem/slots": np.zeros((2, 2))}}

    def make(task_info):
        INFO.append(task_info)
        return Probe()
"""


def test_probe_sees_the_documented_obs_in_the_dataset_env(capsys, tmp_path, monkeypatch, user_error):
    from pipeline.collect import store_attrs
    from pipeline.store import EpisodeStore
    from pipeline.tasks.base import EnvConfig

    env = EnvConfig(cameras=("front",), image_size=24, frame_stride=2).to_dict()  # unlike any preset
    EpisodeStore.create(tmp_path / "data" / "dataset.zarr", store_attrs([TASK], env))
    mod = policy_module(tmp_path, monkeypatch, "probe_obs", PROBE)
    out = tmp_path / "eval"
    proc = dimwam(capsys, "replay", "--policy", f"{mod}:make", "--task", TASK, "-n", 1, "--out", out, "--workers", 0,
                  "--dataset", tmp_path / "data", "--max-steps", 12)
    assert proc.returncode == 0, proc.stderr[-3000:]
    probe = sys.modules[mod]
    (info,) = probe.INFO
    assert info["task"] == TASK and info["seed"] == EVAL_SEED_BASE and info["cameras"] == ["front"]
    assert (info["image_size"], info["frame_stride"], info["max_steps"]) == (24, 2, 12)
    assert info["env_config"] == env and len(info["action_labels"]) == 8 and info["instruction"]
    steps = [o["step"] for o in probe.SEEN]
    assert steps == [0, 3, 6, 9]  # k = 3 actions per call, executed before the next
    assert [o["frame_step"] for o in probe.SEEN] == [0, 2, 6, 8]  # the newest render, every 2nd step
    obs = probe.SEEN[1]
    assert set(obs["images"]) == {"front"} and obs["images"]["front"].shape == (24, 24, 3)
    assert obs["images"]["front"].dtype == np.uint8 and not obs["images"]["front"].flags.writeable
    for key, shape in (("joint_pos", (7,)), ("joint_vel", (7,)), ("gripper_qpos", (2,)), ("eef_pos", (3,)),
                       ("eef_quat", (4,)), ("prev_action", (8,))):
        assert obs[key].shape == shape and obs[key].dtype == np.float32, key
    assert isinstance(obs["instruction"], str) and obs["instruction"] == info["instruction"]
    np.testing.assert_allclose(probe.SEEN[0]["prev_action"][:7], probe.SEEN[0]["joint_pos"])  # step 0: hold
    assert probe.SEEN[1]["prev_action"][-1] == -1.0
    bag = out / "bags" / mod / f"{TASK}_{EVAL_SEED_BASE:07d}"
    r = BagReader(bag)
    assert [decode_array(m)[0].tolist() for _, _, m in r.messages(["/policy/value"])] == [[0], [3], [6], [9]]
    assert "/policy/mem/slots" in r.topics and "/camera/head/image/compressed" not in r.topics
    (rec,) = _rollouts(out)
    assert rec["n_steps"] == 12 and rec["decisions"] == 4 and rec["env_config"] == env
    # the same command again resumes (nothing to run); another policy or env under the same name is refused
    args = ("replay", "--task", TASK, "-n", 1, "--out", out, "--workers", 0, "--max-steps", 12)
    assert dimwam(capsys, *args, "--policy", f"{mod}:make", "--dataset", tmp_path / "data").returncode == 0
    assert len(_rollouts(out)) == 1 and len(probe.INFO) == 1
    (tmp_path / "probe_other.py").write_text(textwrap.dedent(PROBE))
    user_error(dimwam(capsys, *args, "--policy", "probe_other:make", "--name", mod, "--dataset", tmp_path / "data"),
               "another checkpoint or policy", f"policy {mod}:make")
    user_error(dimwam(capsys, *args, "--policy", f"{mod}:make", "--preset", "debug"), "env_config")


# --- bad inputs: one line, non-zero exit -----------------------------------------------------------------

def test_check_actions_accepts_k_by_8_only():
    a, logs = check_actions([[0.0] * 8] * 2, "m:f", "here")
    assert a.shape == (2, 8) and a.dtype == np.float64 and logs == {}
    for bad, needle in ((np.zeros(8), "shape (8,)"), (np.zeros((0, 8)), "shape (0, 8)"), (np.zeros((3, 7)), "(3, 7)"),
                        (np.full((2, 8), np.nan), "NaN"), (np.array([[np.inf] * 8]), "row 0"), ("go", "not a numeric"),
                        ({"act": np.zeros((1, 8))}, "without 'actions'"),
                        ({"actions": np.zeros((1, 8)), "log": {"bad name": 1}}, "'log'")):
        with pytest.raises(DimwamError, match="m:f") as err:
            check_actions(bad, "m:f", "here")
        assert needle in str(err.value) and "\n" not in str(err.value)


BAD_ACT = """
    import numpy as np

    class Bad:
        def act(self, obs):
            return {out}

    def make(task_info):
        return Bad()

    def broken(task_info):
        raise RuntimeError("weights not found")
"""


@pytest.mark.parametrize("out,needle", [("np.zeros(8)", "shape (8,)"), ("np.zeros((0, 8))", "k >= 1"),
                                        ("np.full((4, 8), np.nan)", "non-finite")])
def test_a_bad_action_chunk_is_one_line(capsys, tmp_path, monkeypatch, user_error, out, needle):
    mod = policy_module(tmp_path, monkeypatch, f"bad_act_{abs(hash(out)) % 10**6}", BAD_ACT.format(out=out))
    proc = dimwam(capsys, "replay", "--policy", f"{mod}:make", "--task", TASK, "-n", 1, "--out", tmp_path / "o",
                  "--workers", 0, "--preset", "debug", "--max-steps", 8, "--no-bags")
    user_error(proc, f"{mod}:make", needle, "step 0")


def test_a_factory_that_raises_is_one_line(capsys, tmp_path, monkeypatch, user_error):
    mod = policy_module(tmp_path, monkeypatch, "bad_factory", BAD_ACT.format(out="None"))
    proc = dimwam(capsys, "replay", "--policy", f"{mod}:broken", "--task", TASK, "-n", 1, "--out", tmp_path / "o",
                  "--workers", 0, "--preset", "debug", "--max-steps", 8)
    user_error(proc, "the factory raised RuntimeError: weights not found", "bad_factory.py:", "seed 1000000")
    assert not list((tmp_path / "o").glob("bags/*/*"))  # no half-written bag left behind


@pytest.mark.parametrize("args,needle", [
    (("--policy", "no_such_policy_mod:make"), "no module 'no_such_policy_mod'"),
    (("--policy", "fine_mod:nope"), "has no 'nope' (its callables: make)"),
    (("--policy", "fine_mod"), "give module:factory"),
    (("--policy", "fine_mod:make", "--steps-video", 2), "--steps-video is a checkpoint option"),
    (("--policy", "fine_mod:make", "--dataset", "d", "--preset", "debug"), "not both"),
    (("--policy", "fine_mod:make", "--name", "a", "--name", "b"), "2 --name for 1 --policy"),
    (("--policy", "fine_mod:make", "--name", "a/b"), "a dir name"),
    (("--dataset", "d", "ckpt"), "--dataset applies to --policy rollouts"),
    ((), "nothing to evaluate"),
])
def test_bad_policy_arguments_fail_fast(cli, user_error, tmp_path, args, needle):
    """The real console script, before any simulator starts (fast)."""
    (tmp_path / "fine_mod.py").write_text("def make(task_info):\n    return None\n")
    proc = cli("replay", *args, "--task", TASK, "-n", 1, "--out", tmp_path / "o",
               env={"PYTHONPATH": str(tmp_path)}, timeout=60)
    user_error(proc, needle)
    assert not (tmp_path / "o").exists()


# --- beside a dimwam checkpoint (slow: trains one) ------------------------------------------------------

@pytest.mark.slow
def test_a_checkpoint_and_a_policy_share_one_table(cli, tmp_path):
    data, ckpt, out = tmp_path / "data", tmp_path / "dimwam", tmp_path / "eval"
    for args in (("collect", "--task", TASK, "-n", 1, "--out", data, "--workers", 0, "--image-size", 32),
                 ("encode", data, "--preset", "debug"),
                 ("train", data, "--out", ckpt, "--preset", "debug", "--steps", 1)):
        proc = cli(*args)
        assert proc.returncode == 0, proc.stderr[-3000:]
    proc = cli("replay", ckpt, "--policy", "docs.examples.replay_demo:make_policy", "--task", TASK, "-n", 1,
               "--out", out, "--workers", 2, "--dataset", data, "--max-steps", 40)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert {r["model"] for r in _rollouts(out)} == {"dimwam", "replay_demo"}
    rows = [ln for ln in (out / "results.md").read_text().splitlines() if ln.startswith(("| dimwam", "| replay_demo"))]
    assert {ln.split(" | ")[0] for ln in rows} == {"| dimwam", "| replay_demo"}
    assert {p.name for p in (out / "bags").iterdir()} == {"dimwam", "replay_demo"}
