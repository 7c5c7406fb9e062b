"""What DiM-WAM's memory banks hold from the evidence interval when the decision comes (rollout bags).

    python diagnostics/memory_evidence.py data/eval/OUT/bags/dimwam@handover-decision/observe_and_pick_up_* [--first 6]

Per bag, at the first decision at or after the episode's `decision_step` (the memory state the policy acts on),
from the /memory/bank_<k> topics (`pipeline.analysis.read_trace`, the trace `dimwam analyze` draws): how many
retained events per bank lie inside the evidence interval (event timestamp, in segments, before the interval's
end), the share of the bank's accumulated mass they carry (mean over banks), and in how many banks the single
largest mass is an evidence event. A memory that keeps the evidence has events there in every bank; one that has
lost it, none.
"""
from __future__ import annotations

import argparse

import numpy as np


def at_decision(trace) -> dict:
    """The evidence's hold on the memory at the decision of one rollout trace (pipeline.analysis.MemoryTrace)."""
    meta = trace.meta
    t = min(int(np.searchsorted(trace.steps, meta["decision_step"])), len(trace.steps) - 1)
    end = float(meta["evidence"][1]) / trace.J  # the interval's end, in segments (J control steps each)
    time, mass, valid = trace.time[t], trace.mass[t], trace.valid[t]
    inside = valid & (time < end)
    share = [mass[k][inside[k]].sum() / max(mass[k][valid[k]].sum(), 1e-12) for k in range(len(time))]
    top = [bool(inside[k][np.argmax(np.where(valid[k], mass[k], -np.inf))]) for k in range(len(time)) if valid[k].any()]
    return {"step": int(trace.steps[t]), "events": inside.sum(1).tolist(), "share": float(np.mean(share)),
            "top_in_evidence": int(sum(top)), "banks": len(time)}


def main():
    from pipeline.analysis import read_trace

    ap = argparse.ArgumentParser()
    ap.add_argument("bags", nargs="+")
    ap.add_argument("--first", type=int, default=6, help="bags read, in name order")
    args = ap.parse_args()
    for bag in sorted(args.bags)[:args.first]:
        trace = read_trace(bag)
        if trace is None:
            print(f"{bag}: no /memory topics (a model without memory)")
            continue
        m = at_decision(trace)
        print(f"{bag}: success {trace.meta.get('success')}, decision at step {m['step']}: evidence events per bank "
              f"{m['events']}, {100 * m['share']:.0f}% of the mass; largest mass inside the evidence in "
              f"{m['top_in_evidence']} of {m['banks']} banks")


if __name__ == "__main__":
    main()
