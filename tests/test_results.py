"""The evaluation metrics and tables (pipeline/results.py): Wilson intervals against hand-computed values,
`summarize` / `success_table` / `write_results` on constructed outcomes, and the rollouts.jsonl reader and
run merger of `dimwam results` (pipeline/evaluate.py), with no simulation."""
from __future__ import annotations

import csv
import json
import math

import pytest

from pipeline.errors import DimwamError
from pipeline.evaluate import merge_runs, read_rollouts
from pipeline.results import (choices_table, detail_table, pool_runs, stages_table, success_table, summarize, wilson,
                              write_results)

Z2 = 1.96 ** 2


# --- Wilson score interval --------------------------------------------------------------------------------

@pytest.mark.parametrize("k, n, lo, hi", [  # z = 1.96, computed by hand from the score formula
    (5, 10, 0.23659, 0.76341),  # p = 1/2: symmetric about 1/2
    (8, 10, 0.49016, 0.94332),
    (1, 4, 0.04559, 0.69936),
    (0, 2, 0.0, Z2 / (2 + Z2)),  # k = 0: the lower bound is 0 and the upper z^2 / (n + z^2)
    (2, 2, 2 / (2 + Z2), 1.0),  # k = n: mirrored
])
def test_wilson_matches_hand_computed_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-5)


def test_wilson_is_mirror_symmetric_and_contains_the_estimate():
    for n in (1, 3, 7, 20):
        for k in range(n + 1):
            lo, hi = wilson(k, n)
            lo2, hi2 = wilson(n - k, n)
            assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2), abs=1e-12)
            assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_wilson_narrows_with_n_and_is_undefined_for_no_rollouts():
    widths = [wilson(n // 2, n)[1] - wilson(n // 2, n)[0] for n in (4, 16, 64, 256)]
    assert widths == sorted(widths, reverse=True)
    assert all(math.isnan(x) for x in wilson(0, 0))


# --- summarize and tables ---------------------------------------------------------------------------------

def _o(model, task, tmc, success, stages_done, n_stages=3, choice=None, value=None, n_choices=0):
    return {"model": model, "task": task, "tmc": tmc, "success": success, "stages_done": stages_done,
            "n_stages": n_stages, "choice": choice, "value": value, "n_choices": n_choices}


@pytest.fixture
def outcomes():
    """Model A: pbb 1/4 (M(1)), rab 2/2 (M(1)), press 1/2 (M(n)); model B: pbb 3/4 only."""
    return [
        _o("A", "put_back_block", "M(1)", True, 3, choice=1, value=1, n_choices=4),
        _o("A", "put_back_block", "M(1)", False, 2, choice=2, value=0, n_choices=4),
        _o("A", "put_back_block", "M(1)", False, 1, choice=None, value=3, n_choices=4),  # never chose: wrong
        _o("A", "put_back_block", "M(1)", False, 0, choice=3, value=3, n_choices=4),  # right choice, failed later
        _o("A", "rearrange_blocks", "M(1)", True, 2, n_stages=2, choice=0, value=0, n_choices=2),
        _o("A", "rearrange_blocks", "M(1)", True, 2, n_stages=2, choice=1, value=1, n_choices=2),
        _o("A", "press_button", "M(n)", True, 3),
        _o("A", "press_button", "M(n)", False, 1),
        *[_o("B", "put_back_block", "M(1)", s, 3 if s else 0, choice=v if s else None, value=v, n_choices=4)
          for s, v in ((True, 0), (True, 1), (True, 2), (False, 3))],
    ]


def test_summarize_counts_rates_and_choice_accuracy(outcomes):
    rows = {(r["model"], r["task"]): r for r in summarize(outcomes)}
    assert set(rows) == {("A", "put_back_block"), ("A", "rearrange_blocks"), ("A", "press_button"), ("B", "put_back_block")}
    a = rows[("A", "put_back_block")]
    assert (a["n"], a["sr"]) == (4, 0.25)
    assert (a["sr_lo"], a["sr_hi"]) == pytest.approx(wilson(1, 4))
    assert a["ssr"] == pytest.approx((3 + 2 + 1 + 0) / (3 * 4))
    assert a["choice_acc"] == pytest.approx(2 / 4) and a["chance"] == pytest.approx(1 / 4)
    assert rows[("A", "rearrange_blocks")]["chance"] == pytest.approx(1 / 2)
    assert "choice_acc" not in rows[("A", "press_button")]  # no discrete memory variable: no choice columns
    b = rows[("B", "put_back_block")]
    assert (b["n"], b["sr"], b["choice_acc"]) == (4, 0.75, 0.75)


def _line(table: str, label: str) -> list[str]:
    line = next(ln for ln in table.splitlines() if ln.startswith(f"| {label} "))
    return [c.strip() for c in line.strip("|").split("|")]


def test_success_table_averages_tasks_not_rollouts(outcomes):
    """The M(1) average is the mean of per-task SRs (25% and 100% -> 62.5), not the pooled 3/6 = 50%."""
    table = success_table(summarize(outcomes))
    assert _line(table, "Task")[2:] == ["A", "B"]
    assert _line(table, "put_back_block")[2].startswith("25.0 [") and "(n=4)" in _line(table, "put_back_block")[2]
    assert _line(table, "rearrange_blocks")[3] == "—"  # B was not evaluated there
    # B has one of the two M(1) tasks and one of three overall: its averages say how many they are over
    assert _line(table, "M(1) average")[2:] == ["62.5", "75.0 (1 of 2 tasks)"]
    assert _line(table, "M(n) average")[2:] == ["50.0", "—"]
    assert _line(table, "Overall average")[2:] == [f"{100 * (0.25 + 1 + 0.5) / 3:.1f}", "75.0 (1 of 3 tasks)"]


def test_success_table_without_mn_tasks_has_no_mn_line(outcomes):
    table = success_table(summarize([o for o in outcomes if o["tmc"] == "M(1)"]))
    assert "M(n) average" not in table and "M(1) average" in table


def test_detail_table_shows_choice_against_chance(outcomes):
    table = detail_table(summarize(outcomes))
    cells = _line(table, "A | put_back_block")
    assert cells[2:] == ["4", cells[3], "50.0", "50.0", "25.0"] and cells[3].startswith("25.0 [")
    assert _line(table, "A | press_button")[5:] == ["—", "—"]


def test_write_results_writes_consistent_md_csv_json(outcomes, tmp_path):
    rows = write_results(tmp_path / "out", outcomes)
    out = tmp_path / "out"
    data = json.loads((out / "results.json").read_text())
    assert data["rollouts"] == outcomes and data["rows"] == rows
    with open(out / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert [(r["model"], r["task"], int(r["n"]), float(r["sr"])) for r in table] == \
        [(r["model"], r["task"], r["n"], r["sr"]) for r in rows]
    md = (out / "results.md").read_text()
    assert "at most 4 rollouts per cell" in md and "| M(1) average | — | 62.5 | 75.0 (1 of 2 tasks) |" in md


def test_stages_table_counts_where_rollouts_stop(outcomes):
    """Rollouts by stages completed, 0..n_stages; the task's stage names where every rollout had all of them."""
    named = [dict(o, stage_names=["to_centre", "press_button", "put_back"]) if o["task"] == "put_back_block" else o
             for o in outcomes]
    rows = {(r["model"], r["task"]): r for r in summarize(named)}
    assert rows[("A", "put_back_block")]["stages_hist"] == [1, 1, 1, 1]
    assert rows[("B", "put_back_block")]["stages_hist"] == [1, 0, 0, 3]
    assert rows[("A", "press_button")]["stages_hist"] == [0, 1, 0, 1]
    assert "stage_names" not in rows[("A", "press_button")]  # none given
    table = stages_table(summarize(named))
    assert _line(table, "B | put_back_block")[2:] == ["4", "0: 1 · 1: 0 · 2: 0 · 3: 3", "to_centre, press_button, put_back"]
    assert _line(table, "A | rearrange_blocks")[3:] == ["0: 0 · 1: 0 · 2: 2", "—"]
    # press_button: a count of 1 has 2 stages, a count of 3 has 4; its names then fit no rollout's stages alone
    mixed = [dict(_o("A", "press_button", "M(n)", False, 1, n_stages=2), stage_names=["p1", "p2", "p3", "c"]),
             dict(_o("A", "press_button", "M(n)", True, 4, n_stages=4), stage_names=["p1", "p2", "p3", "c"])]
    [r] = summarize(mixed)
    assert r["stages_hist"] == [0, 1, 0, 0, 1] and "stage_names" not in r


def test_choices_table_shows_each_answers_choices(outcomes, tmp_path):
    """Per answer: rollouts, how many chose, how many right, and the choices made (none last, 2 before 10); a
    model that always takes the same option shows as one choice under every answer."""
    rows = {(r["model"], r["task"]): r for r in summarize(outcomes)}
    assert rows[("A", "put_back_block")]["choices_by_value"] == {"0": {"2": 1}, "1": {"1": 1}, "3": {"3": 1, "null": 1}}
    assert "choices_by_value" not in rows[("A", "press_button")]
    constant = [_o("C", "rearrange_blocks", "M(1)", v == 1, 2, n_stages=2, choice=1, value=v, n_choices=2)
                for v in (0, 1, 1, 0, 1)] + [_o("C", "rearrange_blocks", "M(1)", False, 0, n_stages=2, value=0, n_choices=2)]
    table = choices_table(summarize(constant))
    assert _line(table, "C | rearrange_blocks | 0")[3:] == ["3", "2", "0", "1: 2 · none: 1"]
    assert _line(table, "C | rearrange_blocks | 1")[3:] == ["3", "3", "3", "1: 3"]
    many = [_o("D", "press_button", "M(n)", False, 1, choice=c, value=1, n_choices=3) for c in (10, 2, None, 2)]
    assert _line(choices_table(summarize(many)), "D | press_button | 1")[3:] == ["4", "3", "0", "2: 2 · 10: 1 · none: 1"]
    md = (write_results(tmp_path / "out", constant) and (tmp_path / "out" / "results.md").read_text())
    assert "## Memory choice, by answer" in md and "| C | rearrange_blocks | 1 | 3 | 3 | 3 | 1: 3 |" in md
    write_results(tmp_path / "none", [o for o in outcomes if o["task"] == "press_button"])
    assert "Memory choice" not in (tmp_path / "none" / "results.md").read_text()  # no discrete variable, no table


# --- rollouts.jsonl: reading, repairing, merging runs (`dimwam results`) -----------------------------------

def _rec(model, task, seed, success, ckpt="ck"):
    return dict(_o(model, task, "M(1)", success, 3 if success else 0), seed=seed, n_steps=100,
                checkpoint=f"/{ckpt}/{task}/{model}")


def _write(path, recs, tail=""):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in recs) + tail)
    return path


def test_read_rollouts_drops_and_repairs_a_line_cut_short(tmp_path):
    recs = [_rec("A", "put_back_block", s, s % 2 == 0) for s in range(3)]
    path = _write(tmp_path / "rollouts.jsonl", recs, tail='{"model": "A", "ta')
    assert read_rollouts(path) == recs
    assert path.read_text().endswith('"ta'), "reading without repair must not change the file"
    assert read_rollouts(path, repair=True) == recs
    assert path.read_text() == "".join(json.dumps(r) + "\n" for r in recs)
    # a whole last record whose newline was not written is kept, and the newline is added for the next append
    path.write_text(path.read_text() + json.dumps(recs[0]))
    assert read_rollouts(path, repair=True) == recs + [recs[0]]
    assert path.read_text().endswith("}\n")


@pytest.mark.parametrize("bad", ['{"model": "A"}', "not json", "[1, 2]", "\xff\xfe"])
def test_read_rollouts_names_the_corrupt_line(tmp_path, bad):
    path = _write(tmp_path / "rollouts.jsonl", [_rec("A", "put_back_block", 0, True)], tail=bad + "\n")
    with pytest.raises(DimwamError, match=r"rollouts.jsonl, line 2: not a rollout record"):
        read_rollouts(path)


def test_merge_runs_builds_one_table_from_runs_of_different_tasks(tmp_path):
    a = _write(tmp_path / "run_a" / "rollouts.jsonl",
               [_rec(m, "put_back_block", s, m == "dimwam" and s == 0) for m in ("dimwam", "lingbot-va") for s in range(2)])
    b = _write(tmp_path / "b.jsonl", [_rec(m, "swap_blocks", s, False) for m in ("dimwam", "lingbot-va") for s in range(2)])
    # b's first record again, as when the same run is merged twice: kept once
    c = _write(tmp_path / "c.jsonl", [json.loads(b.read_text().splitlines()[0])])
    recs = merge_runs([a.parent, b, c], tmp_path / "merged")
    assert len(recs) == 8
    out = tmp_path / "merged"
    assert read_rollouts(out / "rollouts.jsonl") == recs
    rows = {(r["model"], r["task"]): r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert set(rows) == {(m, t) for m in ("dimwam", "lingbot-va") for t in ("put_back_block", "swap_blocks")}
    assert rows["dimwam", "put_back_block"]["sr"] == 0.5 and rows["lingbot-va", "put_back_block"]["sr"] == 0.0
    assert all(r["n"] == 2 for r in rows.values())
    md = (out / "results.md").read_text()
    assert "swap_blocks" in md and "put_back_block" in md
    # OUT may be a source: merging it with a new run extends it; an OUT with rollouts not named is refused
    d = _write(tmp_path / "d.jsonl", [_rec("dimwam", "press_button", 0, True)])
    before = (out / "rollouts.jsonl").read_text()
    with pytest.raises(DimwamError, match="holds 8 rollout"):
        merge_runs([d], out)
    assert (out / "rollouts.jsonl").read_text() == before
    assert len(merge_runs([out, d], out)) == 9


def test_merge_runs_refuses_one_name_for_two_checkpoints_and_empty_or_missing_sources(tmp_path):
    a = _write(tmp_path / "a.jsonl", [_rec("dimwam", "put_back_block", 0, True)])
    b = _write(tmp_path / "b.jsonl", [_rec("dimwam", "put_back_block", 0, True, ckpt="other")])
    with pytest.raises(DimwamError, match="is in both .*a.jsonl and .*b.jsonl"):
        merge_runs([a, b], tmp_path / "o")
    assert not (tmp_path / "o" / "rollouts.jsonl").exists()
    with pytest.raises(DimwamError, match="no rollouts.jsonl there"):
        merge_runs([tmp_path / "nowhere"], tmp_path / "o")
    with pytest.raises(DimwamError, match="no rollouts in"):
        merge_runs([_write(tmp_path / "e.jsonl", [])], tmp_path / "o")


def test_merge_runs_by_source_sets_trainings_of_one_model_side_by_side(tmp_path):
    """Two trainings of the same models (another training seed) share model names and evaluation seeds: a plain
    merge refuses them, --by-source names each model after its run; --task keeps one task's rollouts."""
    seed0 = _write(tmp_path / "seed0" / "rollouts.jsonl",
                   [_rec(m, t, s, m == "dimwam" and s == 0, ckpt="s0") for m in ("dimwam", "lingbot-va")
                    for t in ("put_back_block", "swap_blocks") for s in range(2)])
    seed1 = _write(tmp_path / "seed1.jsonl", [_rec(m, "put_back_block", s, False, ckpt="s1")
                                              for m in ("dimwam", "lingbot-va") for s in range(2)])
    with pytest.raises(DimwamError, match="--by-source"):
        merge_runs([seed0.parent, seed1], tmp_path / "plain")
    out = tmp_path / "both"
    recs = merge_runs([seed0.parent, seed1], out, by_source=True, tasks=["put_back_block"])
    assert sorted({r["model"] for r in recs}) == ["dimwam@seed0", "dimwam@seed1", "lingbot-va@seed0", "lingbot-va@seed1"]
    assert {r["task"] for r in recs} == {"put_back_block"} and len(recs) == 8
    rows = {r["model"]: r for r in json.loads((out / "results.json").read_text())["rows"]}
    assert rows["dimwam@seed0"]["sr"] == 0.5 and rows["dimwam@seed1"]["sr"] == 0.0
    header = (out / "results.md").read_text().splitlines()[2]
    assert "dimwam@seed0" in header and "lingbot-va@seed1" in header, header
    before = (out / "rollouts.jsonl").read_text()
    with pytest.raises(DimwamError, match="holds 4 rollout.*choose another --out"):  # seed0's renamed again
        merge_runs([out, seed1], out, by_source=True)
    assert (out / "rollouts.jsonl").read_text() == before
    assert merge_runs([seed0.parent, seed1], out, by_source=True, tasks=["put_back_block"]) == recs  # a rerun
    with pytest.raises(DimwamError, match="holds 4 rollout.*dimwam@seed1"):  # seed1's would be lost: refused
        merge_runs([seed0.parent], out, by_source=True)
    assert (out / "rollouts.jsonl").read_text() == before
    with pytest.raises(DimwamError, match="two are alike"):
        merge_runs([seed0.parent, _write(tmp_path / "x" / "seed0" / "rollouts.jsonl", [])], tmp_path / "o", by_source=True)
    with pytest.raises(DimwamError, match="no rollouts of press_button in"):
        merge_runs([seed0.parent], tmp_path / "o", tasks=["press_button"])


def test_rows_are_ordered_by_task_then_model_as_first_met(outcomes):
    """A model read from a later source (here C, after B's put_back_block) sits with its task, not at the end."""
    late = outcomes + [_o("C", "rearrange_blocks", "M(1)", True, 2, n_stages=2), _o("C", "put_back_block", "M(1)", False, 0)]
    assert [(r["task"], r["model"]) for r in summarize(late)] == [
        ("put_back_block", "A"), ("put_back_block", "B"), ("put_back_block", "C"), ("rearrange_blocks", "A"),
        ("rearrange_blocks", "C"), ("press_button", "A")]
    pooled = pool_runs([{**o, "model": o["model"] + "@r"} for o in late])
    assert [(r["task"], r["model"]) for r in pooled] == [(r["task"], r["model"]) for r in summarize(late)]


def test_pool_runs_pools_each_models_trainings_and_keeps_each_runs_rate(tmp_path):
    """--pool: a model's runs (MODEL@RUN) in one cell, n = the runs' rollouts together, its Wilson interval over
    them, each run's rate beside it; full-task and handover rollouts pooled apart; names without a run left out."""
    def rec(model, seed, success, choice, handover=None):
        return dict(_o(model, "rearrange_blocks", "M(1)", success, 2 if success else 1, n_stages=2, choice=choice,
                       value=0, n_choices=2), seed=seed, handover=handover)
    outcomes = ([rec("dimwam@s0", s, s < 3, 0) for s in range(4)] + [rec("dimwam@s1", s, s < 1, 0 if s < 2 else 1)
                                                                     for s in range(4)]
                + [rec("dimwam@s0", s, s < 2, 0, handover="decision") for s in range(4)]
                + [rec("bc@s0", s, False, None) for s in range(4)] + [rec("plain", 0, True, 0)])
    rows = {(r["model"], r["handover"]): r for r in pool_runs(outcomes)}
    assert set(rows) == {("dimwam", None), ("dimwam", "decision"), ("bc", None)}
    full = rows[("dimwam", None)]
    assert (full["n"], full["sr"], full["runs"], full["run_sr"]) == (8, 0.5, ["s0", "s1"], [0.75, 0.25])
    assert (full["sr_lo"], full["sr_hi"]) == pytest.approx(wilson(4, 8))
    assert full["choice_acc"] == 0.75 and full["run_choice"] == [1.0, 0.5]
    assert rows[("dimwam", "decision")]["runs"] == ["s0"] and rows[("dimwam", "decision")]["sr"] == 0.5
    assert rows[("bc", None)]["choice_acc"] == 0.0 and rows[("bc", None)]["run_choice"] == [0.0]
    write_results(tmp_path / "out", outcomes, pool=True)
    md = (tmp_path / "out" / "results.md").read_text()
    assert md.startswith("## Pooled over runs") and "Runs: s0, s1." in md
    assert "| dimwam | rearrange_blocks | 2 | 8 | 50.0 [" in md and "| 75.0 · 25.0 | 75.0 [" in md
    assert "| dimwam @ decision | rearrange_blocks | 1 | 4 | 50.0 [" in md
    assert md.index("## Pooled") < md.index("## Full-task") < md.index("## Handover")
    assert json.loads((tmp_path / "out" / "results.json").read_text())["pooled"] == pool_runs(outcomes)
    with open(tmp_path / "out" / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["runs"] for r in table if r["model"] == "dimwam"] == ["s0;s1", "s0"]
    assert all(r["runs"] == "" for r in table if "@" in r["model"])
    write_results(tmp_path / "plain", outcomes)
    assert "Pooled" not in (tmp_path / "plain" / "results.md").read_text()


def test_results_cli_pools_runs(cli, user_error, tmp_path):
    a = _write(tmp_path / "a" / "rollouts.jsonl", [_rec("dimwam", "put_back_block", s, s == 0, ckpt="a") for s in (0, 1)])
    b = _write(tmp_path / "b" / "rollouts.jsonl", [_rec("dimwam", "put_back_block", s, True, ckpt="b") for s in (0, 1)])
    user_error(cli("results", a.parent, "--pool", "--out", tmp_path / "o"), "--pool", "--by-source")
    assert not (tmp_path / "o").exists()
    proc = cli("results", a.parent, b.parent, "--by-source", "--pool", "--out", tmp_path / "o")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| dimwam | put_back_block | 2 | 4 | 75.0 [" in proc.stdout and "| 50.0 · 100.0 |" in proc.stdout
    again = cli("results", tmp_path / "o", "--pool", "--out", tmp_path / "o2")  # a merged run's names pool as they are
    assert again.returncode == 0 and (tmp_path / "o2" / "results.md").read_text() == (tmp_path / "o" / "results.md").read_text()


def test_results_cli_by_source_and_task(cli, user_error, tmp_path):
    a = _write(tmp_path / "a" / "rollouts.jsonl", [_rec("dimwam", t, 0, True, ckpt="a") for t in ("put_back_block", "swap_blocks")])
    b = _write(tmp_path / "b" / "rollouts.jsonl", [_rec("dimwam", "put_back_block", 0, False, ckpt="b")])
    user_error(cli("results", a.parent, b.parent, "--out", tmp_path / "o"), "--by-source")
    proc = cli("results", a.parent, b.parent, "--by-source", "--task", "put_back_block", "--out", tmp_path / "o")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "dimwam@a" in proc.stdout and "dimwam@b" in proc.stdout and "swap_blocks" not in proc.stdout
