"""Evaluation metrics and the results tables (docs/design.md, "Evaluation"), shaped like the paper's Tables II-IV.

Per task and model: full-task success rate (SR), stage success ratio (SSR: completed stages / stages, averaged
over rollouts) and, where the task has a discrete memory variable, choice accuracy (the memory-dependent choice
was right) against its chance level. Intervals are Wilson 95% score intervals: with n of a few dozen rollouts
they are wide, and the tables say n beside every rate.
"""
from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from pathlib import Path


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _json_order(text: str) -> tuple:
    """Sort key of JSON-written values: integers by size (2 before 10), null ("none") last."""
    return (text == "null", len(text), text)


def series(row: dict) -> str:
    """A row's model as the tables name it: the model, and for a handover run its point (never one cell with the
    model's full-task rollouts)."""
    return row["model"] if row.get("handover") is None else f"{row['model']} @ {row['handover']}"


def _by_task_then_model(keys) -> list:
    """(model, task, handover) keys ordered by task, then model, then handover point, each in the order first met
    (so that a model read from a later source does not trail the table after the other tasks)."""
    keys = list(keys)
    rank = [{x: i for i, x in enumerate(dict.fromkeys(k[p] for k in keys))} for p in range(3)]  # model, task, point
    return sorted(keys, key=lambda k: (rank[1][k[1]], rank[0][k[0]], rank[2][k[2]]))


def summarize(outcomes: list[dict]) -> list[dict]:
    """Rows per (model, task, handover point) from raw per-rollout outcomes (keys: model, task, success,
    stages_done, n_stages, choice, value, n_choices; handover, handover_step for handover runs), ordered by task,
    then model, each in the order first met."""
    groups = defaultdict(list)
    for o in outcomes:
        groups[(o["model"], o["task"], o.get("handover"))].append(o)
    groups = {k: groups[k] for k in _by_task_then_model(groups)}
    rows = []
    for (model, task, handover), eps in groups.items():
        n, k = len(eps), sum(bool(e["success"]) for e in eps)
        lo, hi = wilson(k, n)
        row = {"model": model, "task": task, "tmc": eps[0].get("tmc", ""), "n": n, "sr": k / n, "sr_lo": lo, "sr_hi": hi,
               "handover": handover,
               "ssr": sum(e["stages_done"] / max(1, e["n_stages"]) for e in eps) / n,
               # rollouts by the number of stages they completed, 0..the most stages any of them had: where they stop
               "stages_hist": [sum(e["stages_done"] == s for e in eps)
                               for s in range(max(e["n_stages"] for e in eps) + 1)]}
        names = {tuple(e.get("stage_names") or ()) for e in eps}
        if len(names) == 1 and all(e["n_stages"] == len(*names) for e in eps):
            row["stage_names"] = list(*names)  # the task's stages, where every rollout had all of them
        kc = eps[0].get("n_choices") or 0
        if kc:
            right = sum(e.get("choice") is not None and e["choice"] == e.get("value") for e in eps)
            c_lo, c_hi = wilson(right, n)
            row.update(choice_acc=right / n, choice_lo=c_lo, choice_hi=c_hi, chance=1.0 / kc)
            # per answer (value of the memory variable): its rollouts and the choices they made (None: none made).
            # A model that always chooses the same way shows here at once, where choice_acc looks like chance.
            by_value = defaultdict(list)
            for e in eps:
                by_value[json.dumps(e.get("value"))].append(e.get("choice"))
            row["choices_by_value"] = {
                v: dict(sorted(((json.dumps(c), cs.count(c)) for c in set(cs)), key=lambda kv: _json_order(kv[0])))
                for v, cs in sorted(by_value.items(), key=lambda kv: _json_order(kv[0]))}
        if handover is not None:  # rollouts in which the policy got control (a step cap can come first)
            row["took_over"] = sum(e.get("handover_step") is not None for e in eps)
        rows.append(row)
    return rows


def _pct(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def success_table(rows: list[dict]) -> str:
    """Table II shape: tasks as rows, models as columns (SR % [95% CI], n), with M(1)/M(n)/overall averages."""
    models = list(dict.fromkeys(r["model"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    by = {(r["model"], r["task"]): r for r in rows}
    head = "| Task | TMC | " + " | ".join(models) + " |"
    lines = [head, "|---|---|" + "---|" * len(models)]
    for t in tasks:
        tmc = next(r["tmc"] for r in rows if r["task"] == t)
        cells = []
        for m in models:
            r = by.get((m, t))
            cells.append("—" if r is None else f"{_pct(r['sr'])} [{_pct(r['sr_lo'])}, {_pct(r['sr_hi'])}] (n={r['n']})")
        lines.append(f"| {t} | {tmc} | " + " | ".join(cells) + " |")
    for label, sel in (("M(1) average", "M(1)"), ("M(n) average", "M(n)"), ("Overall average", None)):
        cells, any_row = [], False
        n_tasks = len({r["task"] for r in rows if sel is None or r["tmc"] == sel})
        for m in models:
            rs = [r for r in rows if r["model"] == m and (sel is None or r["tmc"] == sel)]
            any_row |= bool(rs)
            # a column without some of the tasks averages fewer of them: say so, so that it is not read beside the others
            part = f" ({len(rs)} of {n_tasks} tasks)" if rs and len(rs) < n_tasks else ""
            cells.append("—" if not rs else _pct(sum(r["sr"] for r in rs) / len(rs)) + part)
        if any_row:
            lines.append(f"| {label} | — | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def detail_table(rows: list[dict]) -> str:
    """Per model and task: SR with interval, SSR, choice accuracy against chance."""
    lines = ["| Model | Task | n | SR % [95% CI] | SSR % | Choice acc. % | Chance % |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['task']} | {r['n']} | {_pct(r['sr'])} [{_pct(r['sr_lo'])}, {_pct(r['sr_hi'])}] | "
                     f"{_pct(r['ssr'])} | {_pct(r.get('choice_acc'))} | {_pct(r.get('chance'))} |")
    return "\n".join(lines)


def choices_table(rows: list[dict]) -> str:
    """Per model, task with a discrete memory variable, and answer: rollouts, how many chose, how many chose
    right, and every choice made ("none": the rollout never got to choose)."""
    lines = ["| Model | Task | Answer | n | Chose | Right | Choices made |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        for v, made in r.get("choices_by_value", {}).items():
            n = sum(made.values())
            chose = n - made.get("null", 0)
            cells = " · ".join(f"{'none' if c == 'null' else c}: {k}" for c, k in made.items())
            lines.append(f"| {series(r)} | {r['task']} | {v} | {n} | {chose} | {made.get(v, 0)} | {cells} |")
    return "\n".join(lines)


def stages_table(rows: list[dict]) -> str:
    """Per model and task: how many rollouts completed 0, 1, 2, ... stages (the stages in order, named where the
    task's are fixed): where the models stop, which SSR averages away."""
    lines = ["| Model | Task | n | rollouts by stages completed | stages, in order |", "|---|---|---|---|---|"]
    for r in rows:
        hist = " · ".join(f"{s}: {c}" for s, c in enumerate(r["stages_hist"]))
        lines.append(f"| {r['model']} | {r['task']} | {r['n']} | {hist} | {', '.join(r.get('stage_names', ())) or '—'} |")
    return "\n".join(lines)


def handover_table(rows: list[dict]) -> str:
    """Handover runs (pipeline/handover.py): per model, task and point, the memory choice the policy made after
    taking over, against chance, and the full-task success after the handover, with Wilson intervals."""
    from pipeline.handover import handover_label

    lines = ["| Model | Task | Handover | n | took over | Choice acc. % [95% CI] | Chance % | SR after handover % "
             "[95% CI] | SSR % |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        acc = (f"{_pct(r['choice_acc'])} [{_pct(r['choice_lo'])}, {_pct(r['choice_hi'])}]" if "choice_acc" in r
               else "—")
        lines.append(f"| {r['model']} | {r['task']} | {handover_label(r['handover'])} | {r['n']} | {r['took_over']} | "
                     f"{acc} | {_pct(r.get('chance'))} | {_pct(r['sr'])} [{_pct(r['sr_lo'])}, {_pct(r['sr_hi'])}] | "
                     f"{_pct(r['ssr'])} |")
    return "\n".join(lines)


def run_model(model: str, run: str) -> str:
    """A model's name in a table of several runs of it (`dimwam results --by-source`): MODEL@RUN."""
    return f"{model}@{run}"


def split_run(name: str) -> tuple[str, str | None]:
    """The inverse of `run_model`: MODEL@RUN -> (MODEL, RUN); a name without a run -> (name, None)."""
    model, sep, run = name.rpartition("@")
    return (model, run) if sep else (name, None)


def pool_runs(outcomes: list[dict]) -> list[dict]:
    """Rows per (model, task, handover point) over all runs of a model: the outcomes of models named MODEL@RUN
    (`dimwam results --by-source`) pooled under MODEL. Each row also says its runs ("runs": RUN names, in order
    met) and each run's rates ("run_sr", "run_choice"), the spread between trainings that the pooled interval,
    which treats every rollout as one sample, leaves out. Models named without a run are left out."""
    runs = defaultdict(dict)  # (model, task, handover) -> {run: outcomes}
    for o in outcomes:
        model, run = split_run(o["model"])
        if run is not None:
            runs[(model, o["task"], o.get("handover"))].setdefault(run, []).append(o)
    rows = []
    for key in _by_task_then_model(runs):
        (model, task, handover), by_run = key, runs[key]
        [row] = summarize([{**o, "model": model} for eps in by_run.values() for o in eps])
        per_run = {run: summarize(eps)[0] for run, eps in by_run.items()}
        row.update(runs=list(per_run), run_sr=[r["sr"] for r in per_run.values()])
        if "choice_acc" in row:
            row["run_choice"] = [r["choice_acc"] for r in per_run.values()]
        rows.append(row)
    return rows


def pooled_table(rows: list[dict]) -> str:
    """Per model (over its runs), task and handover point: the pooled rates with their Wilson intervals beside
    each run's rate, so that the spread between trainings reads next to the pooled cell."""
    lines = ["| Model | Task | runs | n | SR % [95% CI] | SR per run % | Choice acc. % [95% CI] | choice per run % | "
             "Chance % | SSR % |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        acc = f"{_pct(r['choice_acc'])} [{_pct(r['choice_lo'])}, {_pct(r['choice_hi'])}]" if "choice_acc" in r else "—"
        lines.append(f"| {series(r)} | {r['task']} | {len(r['runs'])} | {r['n']} | {_pct(r['sr'])} [{_pct(r['sr_lo'])}, "
                     f"{_pct(r['sr_hi'])}] | {' · '.join(map(_pct, r['run_sr']))} | {acc} | "
                     f"{' · '.join(map(_pct, r.get('run_choice', ()))) or '—'} | {_pct(r.get('chance'))} | "
                     f"{_pct(r['ssr'])} |")
    return "\n".join(lines)


def _pooled_sections(rows: list[dict]) -> str:
    full = [r for r in rows if r["handover"] is None]
    runs = sorted({run for r in rows for run in r["runs"]})
    return ("## Pooled over runs: each model's trainings together\n\n"
            f"Runs: {', '.join(runs)}. A pooled cell holds the rollouts of every run of the model (n = runs x "
            "rollouts); its Wilson interval treats them as one sample and so leaves out the spread between "
            "trainings, which the per-run columns show (and the tables below, one column per run).\n\n"
            + (success_table(full) + "\n\n" if full else "") + pooled_table(rows) + "\n")


def _full_sections(rows: list[dict]) -> str:
    n = max(r["n"] for r in rows)
    return ("## Full-task success rate (%), 95% Wilson interval\n\n" + success_table(rows)
            + f"\n\nn is small (at most {n} rollouts per cell): differences inside the intervals are not evidence.\n\n"
            "## Stage success and memory choice\n\n" + detail_table(rows) + "\n\n"
            "## Where the rollouts stop\n\n" + stages_table(rows) + "\n"
            + ("\n## Memory choice, by answer\n\n" + choices_table(rows) + "\n"
               if any("choices_by_value" in r for r in rows) else ""))


def _handover_sections(rows: list[dict]) -> str:
    return ("## Handover: the scripted expert drives up to the point, the policy from there\n\n"
            "The policy watched every frame before the handover (its cache and memory written from them), so its "
            "choice measures its memory; SR counts the stages after the handover too. Not comparable with the "
            "full-task tables: the motor stages before the handover were the expert's.\n\n"
            + handover_table(rows) + "\n"
            + ("\n## Handover: memory choice, by answer\n\n" + choices_table(rows) + "\n"
               if any("choices_by_value" in r for r in rows) else ""))


def write_results(out: Path, outcomes: list[dict], pool: bool = False) -> list[dict]:
    """results.json (raw outcomes), results.csv (rows) and results.md (tables) in `out`: the full-task rollouts'
    tables, then the handover runs' apart. pool: first the tables over each model's runs (`pool_runs`; their rows
    are in results.json as "pooled", and in results.csv with their runs)."""
    out.mkdir(parents=True, exist_ok=True)
    rows = summarize(outcomes)
    pooled = pool_runs(outcomes) if pool else []
    (out / "results.json").write_text(json.dumps({"rollouts": outcomes, "rows": rows, **({"pooled": pooled} if pool
                                                                                        else {})}, indent=1))
    buf = io.StringIO()
    fields = ["model", "task", "tmc", "n", "sr", "sr_lo", "sr_hi", "ssr", "choice_acc", "chance",  # as before
              "handover", "choice_lo", "choice_hi",  # added for handover runs (issue 23)
              *(["runs"] if pool else [])]  # a pooled row's runs, ";"-joined (issue 26); empty for a run's own row
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows + [{**r, "runs": ";".join(r["runs"])} for r in pooled])
    (out / "results.csv").write_text(buf.getvalue())
    full = [r for r in rows if r["handover"] is None]
    hand = [r for r in rows if r["handover"] is not None]
    (out / "results.md").write_text("\n".join(part for part in (_pooled_sections(pooled) if pooled else "",
                                                               _full_sections(full) if full else "",
                                                               _handover_sections(hand) if hand else "") if part))
    return rows
