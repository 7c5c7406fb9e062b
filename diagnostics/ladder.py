"""The ladder table of issue 22 (docs/results.md "The ladder"), built from the outputs of docs/ladder.sh.

    python diagnostics/ladder.py DIR [--out DIR/ladder.md]

DIR is the ladder's OUT (data/eval/ladder) or its published copy (docs/runs/ladder): `rollouts.jsonl` (the
closed-loop rollouts, one model per rung), `chunk_error_<task>_<rung>.txt` (diagnostics/offline_actions.py on held-out
demonstrations) and `train_<task>_<rung>.json` (steps, summed step time and the command, from the checkpoint's
metrics.jsonl). One row per rung in RUNGS order: the rung it changes and what it changes, the memory-free stages
completed closed loop (put_back_block's to_centre and press_button, swap_blocks' move_1), the teacher-forced
chunk error as a ratio to holding still (< 1: better than standing still), training time and command. Where a
rung also has handover rollouts (`dimwam replay --handover decision`: the expert drives up to the memory decision,
the rung's policy from there; pipeline/handover.py), two more columns give put_back_block's choice (the mat the
block went to is its start mat) and success after the handover; the stage columns count full-task rollouts only.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

# rung -> (the rung it changes, what it changes); the training options are in docs/ladder.sh. A rung whose name
# ends in -n0, -s1n0, -bin or -cont is its parent's checkpoint replayed another way (noise scale 0; one Euler step
# from zero noise; the gripper command executed as its sign, `dimwam replay`'s default since this ladder, or as
# predicted). The bc rungs without -bin ran before that default: their gripper command was executed as predicted.
RUNGS = {
    "bc": ("", "the reference: conv head over the 30-frame window (every 3rd frame) + latest action, MSE, "
               "16-action chunks, 8 executed"),
    "bc-flow": ("bc", "regression -> flow matching on the chunk (the WAM's schedule, velocity target, 10 Euler "
                      "steps, fresh noise per decision)"),
    "bc-j4": ("bc", "16-action chunks, 8 executed -> 4-action chunks, all 4 executed (the WAM's J = 4: a decision "
                    "every 0.2 s)"),
    "bc-flow-j4": ("bc-flow", "16-action chunks, 8 executed -> 4, all executed (the WAM's J = 4)"),
    "bc-flow-x0": ("bc-flow", "the flow network predicts the clean chunk instead of the velocity (flow."
                              "action_prediction sample: an MSE on the chunk at a drawn noise level; the same "
                              "sampler, v = (x_s - x^) / s)"),
    "bc-flow-x0-bal": ("bc-flow-x0", "swap_blocks: 60 demonstrations balanced over the 6 start layouts, 10 each "
                                     "(`dimwam collect --balance`; the 50 of the other rungs hold 12/2/5/10/8/13)"),
    "bc-flow-j4-n0": ("bc-flow-j4", "replayed with noise scale 0 (deterministic chunks)"),
    "bc-flow-j4-bin": ("bc-flow-j4", "replayed with the gripper command executed as its sign"),
    "bc-flow-s1n0": ("bc-flow", "replayed in one Euler step from zero noise (the flow model's estimate of the mean "
                                "chunk, what a regression predicts)"),
    "lingbot-va-2400": ("", "the world action model without memory (the LingBot-VA baseline), the suite's recipe "
                            "(action-history dropout 1, no imagined frame for the actions), at step 2,400 of 6,000"),
    "lingbot-va-2400-cont": ("lingbot-va-2400", "replayed with the gripper command as predicted (--continuous-gripper)"),
    "lingbot-va-reg-2400": ("lingbot-va-2400", "flow matching -> regression of the action chunk "
                                               "(objective.action_regression), at step 2,400"),
    "wam-act": ("bc-flow-j4", "conv head + MLP -> the WAM's transformer (no memory) on 8 tokens per frame, every "
                              "frame of the window; the actions' loss alone, no history augmentations; the BC's "
                              "optimiser and budget"),
    "wam-act-reg": ("bc-j4", "conv head + MLP -> the WAM's transformer (no memory) on 8 tokens per frame, every "
                             "frame of the window, the chunk regressed (objective.action_regression); the actions' "
                             "loss alone, no history augmentations; the BC's optimiser and budget"),
    "wam-act-x0": ("bc-flow-x0", "conv head + MLP -> the WAM's transformer (no memory) on 8 tokens per frame, "
                                 "every frame of the window, and with it the WAM's J = 4 (4-action chunks, all "
                                 "executed); the clean-chunk flow, the actions' loss alone, no history "
                                 "augmentations; the BC's optimiser and budget (wam-act-reg with the chunk denoised)"),
    "wam-vid-x0": ("wam-act-x0", "the video loss back (lambda_video 1: the future latents denoised beside the "
                                 "actions, which still do not see the imagined frame)"),
    "wam-act-x0-1500": ("wam-act-x0", "half the steps (1,500; the same cosine schedule over them)"),
    "wam-act-x0-h4": ("wam-act-x0", "4-action chunks, all executed -> an action horizon of 4 segments, 2 executed "
                                    "(16-action chunks, 8 executed, as the BC reference; a decision every 0.4 s)"),
    "wam-act-x0-h4-1500": ("wam-act-x0-h4", "half the steps (1,500; the same cosine schedule over them)"),
    "wam-act-x0-h4-b4": ("wam-act-x0-h4", "half the batch (4 windows per step instead of 8: half the step cost and "
                                          "half the samples, the same 3,000 steps)"),
    "wam-act-x0-h4-bf16": ("wam-act-x0-h4", "the loss's forward pass under bfloat16 autocast (train.precision bf16; "
                                            "weights, gradients and optimiser fp32)"),
    "wam-act-x0-h4-g4": ("wam-act-x0-h4", "the predicted chunk packed 4 actions per noisy token (model.backbone."
                                          "actions_per_token 4: 4 noisy action tokens per segment instead of 16)"),
    "wam-vid-x0-h4-b4": ("wam-act-x0-h4-b4", "the video loss back (lambda_video 1: the future latents denoised beside "
                                            "the actions, which still do not see the imagined frame)"),
    "wam-mem-x0-h4-b4": ("wam-act-x0-h4-b4", "DiM-WAM's memory: 8 x 12 DHEM and the progress head (the default "
                                            "preset's), on the balanced data"),
    "wam-mem-x0-h4-g4": ("wam-act-x0-h4-g4", "DiM-WAM's memory: 8 x 12 DHEM and the progress head (the default "
                                            "preset's)"),
    "wam-mem-x0": ("wam-act-x0", "DiM-WAM's memory: 8 x 12 DHEM and the progress head (the default preset's)"),
    "wam-mem-x0-1500": ("wam-act-x0-1500", "DiM-WAM's memory: 8 x 12 DHEM and the progress head (the default "
                                           "preset's), at 1,500 steps"),
    "wam-ctx": ("wam-act", "loss only on segments whose history is a whole 30-frame window, as at inference "
                           "(windows of 60 segments, 4 per step)"),
}
# the stages a column counts: task -> [(label, stages done at least)]
STAGES = {"put_back_block": [("to_centre", 1), ("press_button", 2)], "swap_blocks": [("move_1", 1)]}


def chunk_ratio(path: Path) -> float | None:
    if not path.exists():
        return None
    m = re.search(r"hold-last-action error = ([0-9.]+)", path.read_text())
    return float(m.group(1)) if m else None


def table(root: Path) -> str:
    from pipeline.evaluate import read_rollouts

    every = read_rollouts(root / "rollouts.jsonl") if (root / "rollouts.jsonl").exists() else []
    recs = [r for r in every if r.get("handover") is None]
    hand = [r for r in every if r.get("handover") == "decision" and r["task"] == "put_back_block"]
    cols = [(t, label, k) for t, stages in STAGES.items() for label, k in stages]
    head = ["rung", "from", "change"] + [f"{t} {label}" for t, label, _ in cols] + \
        [f"chunk error / hold ({t})" for t in STAGES]
    if hand:
        head += ["put_back_block handover: right mat (chance 1/4)", "handover: success"]
    head += ["training (step time)", "command"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for rung, (parent, change) in RUNGS.items():
        cells = [rung, parent or "—", change]
        for t, _, k in cols:
            rs = [r for r in recs if r["model"] == rung and r["task"] == t]
            cells.append(f"{sum(r['stages_done'] >= k for r in rs)}/{len(rs)}" if rs else "—")
        for t in STAGES:
            ratio = chunk_ratio(root / f"chunk_error_{t}_{rung}.txt")
            cells.append(f"{ratio:.2f}" if ratio is not None else "—")
        if hand:
            hs = [r for r in hand if r["model"] == rung]
            cells += ([f"{sum(r.get('choice') == r.get('value') for r in hs)}/{len(hs)}",
                       f"{sum(bool(r['success']) for r in hs)}/{len(hs)}"] if hs else ["—", "—"])
        base = re.sub(r"-(n0|bin|cont|s1n0)$", "", rung)  # a replay-only rung's training is its parent's
        trains = [(t, json.loads(p.read_text())) for t in STAGES if (p := root / f"train_{t}_{base}.json").exists()]
        cells.append("; ".join(f"{x['steps']} steps, {x['train_s'] / 60:.0f} min ({t})" for t, x in trains) or "—")
        cells.append(f"`{' '.join(trains[0][1]['command'].split())}`" if trains else "—")  # one line
        if any(c != "—" for c in cells[3:-2]):  # measured: rollouts or a chunk error
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="default: DIR/ladder.md")
    args = ap.parse_args()
    text = table(args.dir)
    (args.out or args.dir / "ladder.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
