"""The protocol audit (paper Table I, pipeline/audit.py) on constructed episode metadata, and `dimwam audit` on a
small dataset built with `EpisodeStore.create` (no simulation: the audit reads metadata only).

At decision step d a window of W frames taken every S steps covers the time (d - W·S, d]; the evidence
interval [start, end) overlaps it iff end > d - W·S (intervals in continuous time, as pipeline/audit.py says).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.audit import audit, audit_markdown, evidence_visible
from pipeline.errors import DimwamError
from pipeline.store import EpisodeStore
from pipeline.tasks import task_class


def info(end, decision, task="put_back_block", k=4, seed=0):
    return {"task": task, "seed": seed, "evidence": [0, end], "decision_step": decision, "n_choices": k}


# --- the window rule --------------------------------------------------------------------------------------

@pytest.mark.parametrize("end, decision, window, stride, inside", [
    (40, 200, 30, 4, False),  # the window covers (80, 200]
    (80, 200, 30, 4, False),  # [0, 80) ends where the window begins: no overlap
    (81, 200, 30, 4, True),  # [0, 81) overlaps (80, 200]
    (40, 200, 30, 8, True),  # a longer stride reaches back to (-40, 200]
    (40, 200, 50, 4, True),  # so does a longer window
])
def test_evidence_inside_the_window(end, decision, window, stride, inside):
    assert evidence_visible(info(end, decision), window, stride) is inside


def test_the_window_boundary_moves_with_window_times_stride():
    for d, W, S in ((200, 30, 4), (500, 30, 8), (90, 10, 1)):
        assert not evidence_visible(info(d - W * S, d), W, S)
        assert evidence_visible(info(d - W * S + 1, d), W, S)
        assert evidence_visible(info(d, d), W, S)  # evidence still on screen at the decision


def test_missing_evidence_end_or_decision_is_a_user_error():
    with pytest.raises(DimwamError, match="no evidence end or decision step"):
        evidence_visible(info(None, 200), 30, 4)
    with pytest.raises(DimwamError, match="no evidence end or decision step"):
        evidence_visible(info(40, None), 30, 4)


# --- rows and chance --------------------------------------------------------------------------------------

def test_chance_outside_is_one_over_k_and_inside_is_certainty():
    eps = [info(40, 200, seed=s) for s in range(3)]
    (row,) = audit(eps, ["head", "front"], 30, 4)
    assert (row["visible"], row["chance"], row["evidence_in_window"]) == ("No", 0.25, 0.0)
    assert (row["episodes"], row["min_gap_steps"], row["window_steps"], row["cameras"]) == (3, 160, 120, "head+front")
    (row,) = audit(eps, ["head", "front"], 30, 8)  # the stride alone moves the evidence into the window
    assert (row["visible"], row["chance"]) == ("Yes", 1.0)


def test_a_task_inside_the_window_by_design_is_flagged():
    """press_twice keeps the paper's ceiling effect (its evidence in the window on purpose): the row says so."""
    assert task_class("press_twice").evidence_in_window and not task_class("put_back_block").evidence_in_window
    eps = [info(45, 86, task="press_twice", k=3, seed=s) for s in range(2)] + [info(40, 200)]
    rows = {r["task"]: r for r in audit(eps, ["head"], 30, 4, by_design={"press_twice"})}
    assert (rows["press_twice"]["visible"], rows["press_twice"]["chance"], rows["press_twice"]["by_design"]) == \
        ("Yes", 1.0, True)
    assert not rows["put_back_block"]["by_design"]
    table = audit_markdown(list(rows.values())).splitlines()
    assert "by design: not a memory test" in next(line for line in table if "press_twice" in line)
    assert "by design" not in next(line for line in table if "put_back_block" in line)


def test_partly_visible_mixes_certainty_and_guessing():
    eps = [info(40, 200, seed=0), info(150, 200, seed=1)]  # outside, inside
    (row,) = audit(eps, ["head"], 30, 4)
    assert row["visible"] == "50%" and row["evidence_in_window"] == 0.5
    assert row["chance"] == pytest.approx(0.5 * 1.0 + 0.5 * 0.25)
    assert row["min_gap_steps"] == 50


def test_a_task_without_a_discrete_memory_variable_has_no_chance_level():
    (row,) = audit([info(40, 200, task="swap_blocks", k=0)], ["head"], 30, 4)
    assert row["chance"] is None and "| swap_blocks | head | 30 | 4 | No | — |" in audit_markdown([row])


def test_a_leaking_camera_makes_the_evidence_visible_whatever_the_window():
    eps = [info(40, 600), info(40, 700, seed=1)]
    leaks = {"put_back_block": {"wrist": "pose leaks the start"}}
    (row,) = audit(eps, ["head", "front", "wrist"], 30, 4, leaks)
    assert (row["visible"], row["chance"], row["leaking_cameras"]) == ("Yes", 1.0, ["wrist"])
    assert row["evidence_in_window"] == 0.0  # the window alone would not show it
    assert "Yes (leak: wrist)" in audit_markdown([row])
    (row,) = audit(eps, ["head", "front"], 30, 4, leaks)  # without the wrist view: no leak
    assert (row["visible"], row["chance"], row["leaking_cameras"]) == ("No", 0.25, [])


def test_rows_are_per_task():
    rows = audit([info(40, 200), info(40, 200, task="press_button", k=3)], ["head"], 30, 4)
    assert [(r["task"], r["chance"]) for r in rows] == [("put_back_block", 0.25), ("press_button", pytest.approx(1 / 3))]


@pytest.mark.parametrize("window, stride", [(0, 4), (30, 0), (-1, 1)])
def test_window_and_stride_must_be_positive(window, stride):
    with pytest.raises(DimwamError, match="--window and --stride must be >= 1"):
        audit([info(40, 200)], ["head"], window, stride)


# --- `dimwam audit` on a small dataset --------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    """Two put_back_block episodes whose evidence ends 80 and 170 steps before a decision at step 250."""
    path = tmp_path_factory.mktemp("audit") / "dataset.zarr"
    store = EpisodeStore.create(path, {"frame_stride": 4})
    for seed, end in ((0, 170), (1, 80)):
        steps = {"action": np.zeros((300, 8), np.float32)}
        frames = {"frame_step": np.arange(0, 300, 4, dtype=np.int32)}
        store.append_episode(steps, frames, {**info(end, 250, seed=seed), "success": True, "tmc": "M(1)"})
    return path


def test_audit_command_matches_the_library(cli, small_store):
    proc = cli("audit", small_store, "--json", "--window", 30, "--stride", 4)
    assert proc.returncode == 0, proc.stderr
    (row,) = json.loads(proc.stdout)
    eps = EpisodeStore.open(small_store).infos()
    leaks = {"put_back_block": task_class("put_back_block").leaking_cameras}
    assert row == json.loads(json.dumps(audit(eps, ["head", "front"], 30, 4, leaks)[0]))
    assert (row["visible"], row["min_gap_steps"], row["chance"]) == ("50%", 80, pytest.approx(0.625))


def test_audit_command_takes_the_window_the_model_sees_from_the_dataset(cli, tmp_path):
    """Without --stride: the dataset's frame stride x the task's input-frame stride (M(n) tasks see every 2nd
    frame), per task; a dataset collected at --frame-stride 8 widens the window with it."""
    for frame_stride, tmc, want in ((4, "M(1)", 120), (8, "M(1)", 240), (4, "M(n)", 240)):
        path = tmp_path / f"s{frame_stride}{tmc}" / "dataset.zarr"
        store = EpisodeStore.create(path, {"frame_stride": frame_stride})
        store.append_episode({"action": np.zeros((300, 8), np.float32)},
                             {"frame_step": np.arange(0, 300, frame_stride, dtype=np.int32)},
                             {**info(100, 250), "success": True, "tmc": tmc})
        proc = cli("audit", path, "--json")
        assert proc.returncode == 0, proc.stderr
        (row,) = json.loads(proc.stdout)
        assert (row["window"], row["window_steps"]) == (30, want), (frame_stride, tmc, row)
        assert row["visible"] == ("Yes" if want > 150 else "No")  # the evidence ends 150 steps before


def test_audit_command_markdown_with_the_wrist_view(cli, small_store):
    proc = cli("audit", small_store, "--cameras", "head,front,wrist", "--window", 10, "--stride", 4)
    assert proc.returncode == 0, proc.stderr
    assert "| put_back_block | head+front+wrist | 10 | 4 | Yes (leak: wrist) | 100 | 80 / 40 |" in proc.stdout


def test_audit_command_bad_inputs(cli, user_error, small_store, tmp_path):
    user_error(cli("audit", small_store, "--window", 0), "--window and --stride must be >= 1")
    user_error(cli("audit", tmp_path / "missing"), "does not exist")
