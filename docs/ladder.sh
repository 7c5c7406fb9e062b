#!/usr/bin/env bash
# The ladder of issue 22 (docs/results.md "The ladder"): from a behaviour-cloning policy that learns the motor
# skill to the world action model's recipe, one change per rung, each rung measured the same way.
#
#   bash docs/ladder.sh TASK [RUNG...]       # default rungs: all of RUNGS below, in order
#
# For each rung: train it on DATA/<dir of TASK> into CKPT/TASK/RUNG (one core), then EPISODES closed-loop rollouts
# from the held-out seeds 1,000,000.. into OUT (one worker), then the teacher-forced chunk error on the held-out
# demonstrations HELDOUT/<dir> (diagnostics/offline_actions.py) into OUT/chunk_error_TASK_RUNG.txt. Every step resumes:
# rerun after an interruption and finished work is kept. Run one task per core, e.g.
#   bash docs/ladder.sh put_back_block & bash docs/ladder.sh swap_blocks &
# The table: `python diagnostics/ladder.py OUT` (rung, change, stage counts, chunk error, training time, command).
# Settings (environment): EPISODES [20]  CKPT [data/ckpt/ladder]  OUT [data/eval/ladder]  DATA [data]
#   HELDOUT [data/heldout]  LOGS [data/logs]  FULL [1]: the full-task rollouts (0: skip them)
#   TRAIN_THREADS [1]: torch threads of the training  HANDOVER []: also EPISODES rollouts with `dimwam replay --handover HANDOVER` (e.g. decision) into OUT
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES=${EPISODES:-20}; CKPT=${CKPT:-data/ckpt/ladder}; OUT=${OUT:-data/eval/ladder}; DATA=${DATA:-data}
HELDOUT=${HELDOUT:-data/heldout}; LOGS=${LOGS:-data/logs}; FULL=${FULL:-1}; HANDOVER=${HANDOVER:-}
task=${1:?usage: docs/ladder.sh TASK [RUNG...]}; shift
case $task in put_back_block) dir=pbb ;; *) dir=$task ;; esac
# rung -> `dimwam train` options; each rung changes one thing of the one before it (diagnostics/ladder.py has the words)
declare -A RUNG=(
  [bc]="--model bc"
  [bc-flow]="--model bc --set model.bc.objective=flow"
  [bc-flow-j4]="--model bc --set model.bc.objective=flow --set model.bc.chunk=4 --set model.bc.execute=4"
  [bc-flow-x0]="--model bc --set model.bc.objective=flow --set model.flow.action_prediction=sample"
  [bc-j4]="--model bc --set model.bc.chunk=4 --set model.bc.execute=4"
  # the world action model without memory (the LingBot-VA baseline's network), trained on the actions alone, with
  # the BC reference's optimiser and sample budget and without the history augmentations
  [wam-act]="--memory none --set model.objective.lambda_video=0 --set model.objective.skip_video_prob=1
    --set model.objective.action_history_dropout=1 --set model.objective.noisy_history_p=0
    --set model.objective.kv_dropout=0 --set train.lr=1e-3 --set train.batch_size=8 --set train.steps=3000
    --set train.lr_schedule=cosine --set train.weight_decay=1e-4"
  # wam-act, with loss only on segments whose history is a whole window (as at inference): windows of 60 segments,
  # 4 per step (the same tokens per step as 8 of 30)
)
# wam-act with the chunk regressed (as the BC reference's) instead of denoised: the network alone against the BC head
RUNG[wam-act-reg]="${RUNG[wam-act]} --set model.objective.action_regression=true"
# wam-act with the flow network predicting the clean chunk (bc-flow-x0's change)
RUNG[wam-act-x0]="${RUNG[wam-act]} --set model.flow.action_prediction=sample"
# wam-act-x0 with the video loss back (the world action model's joint objective; the actions still do not see
# the imagined frame, as the suite's recipe)
RUNG[wam-vid-x0]="${RUNG[wam-act-x0]/--set model.objective.lambda_video=0/--set model.objective.lambda_video=1}"
RUNG[wam-ctx]="${RUNG[wam-act]/--set train.batch_size=8/--set train.batch_size=4} --set model.objective.full_context=true
  --set model.objective.segments=60"
# wam-act-x0 with DiM-WAM's memory (8 x 12 DHEM and the progress head, the default preset's): the memory rung
RUNG[wam-mem-x0]="${RUNG[wam-act-x0]/--memory none/}"
# the same two at half the steps (1,500; a memory step costs ~1.5x a memory-free one on CPU)
RUNG[wam-mem-x0-1500]="${RUNG[wam-mem-x0]/train.steps=3000/train.steps=1500}"
RUNG[wam-act-x0-1500]="${RUNG[wam-act-x0]/train.steps=3000/train.steps=1500}"
# wam-act-x0 with an action horizon of 4 segments, 2 executed per decision: 16-action chunks, 8 executed, as the BC
# reference (model.backbone.action_horizon, model.flow.execute_segments; dimwam/wam.py)
RUNG[wam-act-x0-h4]="${RUNG[wam-act-x0]} --set model.backbone.action_horizon=4 --set model.flow.execute_segments=2"
RUNG[wam-act-x0-h4-1500]="${RUNG[wam-act-x0-h4]/train.steps=3000/train.steps=1500}"
# the step cost (issue 22: one training <= 60 min on 2 cores): wam-act-x0-h4 at half the batch (4 windows per step,
# half the samples); and DiM-WAM's memory on it (the memory rung of the h4 recipe)
RUNG[wam-act-x0-h4-b4]="${RUNG[wam-act-x0-h4]/train.batch_size=8/train.batch_size=4}"
RUNG[wam-mem-x0-h4-b4]="${RUNG[wam-act-x0-h4-b4]/--memory none/}"
# the step cost without fewer samples: wam-act-x0-h4 with the loss's forward pass under bfloat16 autocast
# (train.precision; ~1.3x a CPU step here)
RUNG[wam-act-x0-h4-bf16]="${RUNG[wam-act-x0-h4]} --set train.precision=bf16"
# the step cost without fewer samples: wam-act-x0-h4 with the predicted chunk packed 4 actions per token (one per
# segment it covers: 4 noisy action tokens per segment instead of 16; model.backbone.actions_per_token;
# ~1.9x a step, bench/action_tokens.py)
RUNG[wam-act-x0-h4-g4]="${RUNG[wam-act-x0-h4]} --set model.backbone.actions_per_token=4"
# DiM-WAM's memory (8 x 12 DHEM and the progress head) on wam-act-x0-h4-g4: the memory rung at the full batch
RUNG[wam-mem-x0-h4-g4]="${RUNG[wam-act-x0-h4-g4]/--memory none/}"
# wam-act-x0-h4-b4 with the video loss back (wam-vid-x0's change: the future latents denoised beside the actions,
# which still do not see the imagined frame)
RUNG[wam-vid-x0-h4-b4]="${RUNG[wam-act-x0-h4-b4]/--set model.objective.lambda_video=0/--set model.objective.lambda_video=1}"
ORDER=(bc bc-flow bc-flow-j4 bc-flow-x0 bc-j4 wam-act wam-act-reg wam-act-x0 wam-vid-x0 wam-ctx wam-mem-x0)
rungs=("$@"); [ ${#rungs[@]} -gt 0 ] || rungs=("${ORDER[@]}")
for r in "${rungs[@]}"; do [ -n "${RUNG[$r]+x}" ] || { echo "docs/ladder.sh: unknown rung '$r' (${ORDER[*]})" >&2; exit 2; }; done
mkdir -p "$LOGS" "$OUT"
for r in "${rungs[@]}"; do
  ck=$CKPT/$task/$r
  printf '\n== %s %s: train %s\n' "$task" "$r" "$(date -u +%FT%TZ)" >> "$LOGS/ladder_$task.log"
  # shellcheck disable=SC2086
  OMP_NUM_THREADS=${TRAIN_THREADS:-1} dimwam train "$DATA/$dir" --out "$ck" --resume ${RUNG[$r]} >> "$LOGS/ladder_$task.log" 2>&1
  python - "$ck" "$OUT/train_${task}_$r.json" "dimwam train $DATA/$dir --out $ck ${RUNG[$r]}" <<'PY'
import json, sys
rows = [json.loads(x) for x in open(f"{sys.argv[1]}/metrics.jsonl") if x.strip()]
json.dump({"steps": rows[-1]["step"], "train_s": sum(r["time_s"] for r in rows), "command": sys.argv[3],
           "loss_action_last100": sum(r["loss_action"] for r in rows[-100:]) / len(rows[-100:])}, open(sys.argv[2], "w"))
PY
  printf '\n== %s %s: replay %s\n' "$task" "$r" "$(date -u +%FT%TZ)" >> "$LOGS/ladder_$task.log"
  (
    flock 9  # one replay into OUT at a time (the other task's may be running)
    if [ "$FULL" = 1 ]; then
      OMP_NUM_THREADS=1 dimwam replay "$ck" --task "$task" --episodes "$EPISODES" --workers 1 --out "$OUT" \
        >> "$LOGS/ladder_$task.log" 2>&1
    fi
    if [ -n "$HANDOVER" ]; then
      OMP_NUM_THREADS=1 dimwam replay "$ck" --task "$task" --episodes "$EPISODES" --workers 1 --out "$OUT" \
        --handover "$HANDOVER" >> "$LOGS/ladder_$task.log" 2>&1
    fi
  ) 9> "$LOGS/.ladder_replay.lock"
  if [ -d "$HELDOUT/$dir" ] && [ ! -s "$OUT/chunk_error_${task}_$r.txt" ]; then
    OMP_NUM_THREADS=1 python diagnostics/offline_actions.py "$HELDOUT/$dir" "$ck" --episodes 10 --segments 1000 \
      > "$OUT/chunk_error_${task}_$r.txt.tmp" && mv "$OUT/chunk_error_${task}_$r.txt.tmp" "$OUT/chunk_error_${task}_$r.txt"
  fi
done
