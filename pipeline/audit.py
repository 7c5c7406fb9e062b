"""The evaluation-protocol audit (paper Table I; docs/design.md, "Evaluation"):
is the memory evidence inside the local window?

At the decision step d, a policy with a window of W frames taken every S control steps sees the steps
(d - W·S, d]. The evidence interval [start, end) is visible there iff end > d - W·S. If it is visible, a
policy without memory can in principle choose right every time (chance 100%); otherwise its ideal choice
accuracy is 1/k for a memory variable with k values. A camera that keeps the evidence visible after the
interval (the paper found the wrist view leaks the initial state through the arm's pose) counts as visible.
Leaks are declared per task (`MemoryTaskEnv.leaking_cameras`): they cannot be read off the metadata; so is a task
whose evidence is meant to be inside the window (`MemoryTaskEnv.evidence_in_window`, press_twice), flagged in the
table as "(by design)": its row is not a memory test.
"""
from __future__ import annotations

from collections import defaultdict

from pipeline.errors import DimwamError


def evidence_visible(info: dict, window: int, stride: int) -> bool:
    end, d = info["evidence"][1], info.get("decision_step")
    if end is None or d is None:
        raise DimwamError(f"episode {info.get('task')}/{info.get('seed')} has no evidence end or decision step; "
                          "it was not collected by a task with a memory variable")
    return end > d - window * stride


def audit(infos: list[dict], cameras: list[str], window: int, stride: int | dict[str, int],
          leaks: dict[str, dict] | None = None, by_design=()) -> list[dict]:
    """One row per task: episodes, fraction with evidence in the window, leaking cameras, chance level.
    stride: control steps between the window's frames, one for every task or per task name; by_design: the tasks
    whose evidence is inside the window on purpose (their rows say so)."""
    strides = stride if isinstance(stride, dict) else None
    if window < 1 or min(strides.values() if strides else [stride]) < 1:
        raise DimwamError(f"--window and --stride must be >= 1, got {window} and {stride}")
    by_task = defaultdict(list)
    for i in infos:
        by_task[i["task"]].append(i)
    rows = []
    for task, eps in by_task.items():
        stride = strides[task] if strides else stride
        inside = sum(evidence_visible(i, window, stride) for i in eps)
        leak = sorted(c for c in cameras if c in (leaks or {}).get(task, {}))
        k = eps[0].get("n_choices") or 0
        visible_frac = 1.0 if leak else inside / len(eps)
        chance = None if not k else visible_frac + (1 - visible_frac) / k
        gap = min(i["decision_step"] - i["evidence"][1] for i in eps)
        rows.append({"task": task, "cameras": "+".join(cameras), "window": window, "stride": stride,
                     "episodes": len(eps), "evidence_in_window": inside / len(eps), "leaking_cameras": leak,
                     "visible": "Yes" if visible_frac == 1 else ("No" if visible_frac == 0 else f"{visible_frac:.0%}"),
                     "chance": chance, "min_gap_steps": gap, "window_steps": window * stride,
                     "by_design": task in by_design})
    return rows


def audit_markdown(rows: list[dict]) -> str:
    lines = ["| Task | Camera views | Window | Stride | Evidence visible | Chance (%) | min gap / window (steps) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        chance = "—" if r["chance"] is None else f"{100 * r['chance']:.0f}"
        vis = r["visible"] + (f" (leak: {', '.join(r['leaking_cameras'])})" if r["leaking_cameras"] else "")
        vis += " (by design: not a memory test)" if r.get("by_design") else ""
        lines.append(f"| {r['task']} | {r['cameras']} | {r['window']} | {r['stride']} | {vis} | {chance} | "
                     f"{r['min_gap_steps']} / {r['window_steps']} |")
    return "\n".join(lines)
