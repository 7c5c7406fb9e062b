#!/usr/bin/env bash
# The experiment of docs/results.md (issue 7), task by task, with the project's own commands only.
#
#   bash docs/suite.sh [TASK...]        # default: the five tasks, in the order below
#
# For each task: DiM-WAM 8x12 and the no-memory baseline (LingBot-VA) trained on the same dataset with the same
# preset, side by side (one core each), then EPISODES closed-loop rollouts of each on the same held-out seeds into
# one OUT, whose results.md is the suite table. Every stage resumes: rerun the same command after an interruption
# and finished work is kept (trainings continue from their last checkpoint, replay skips the rollouts it has).
# Settings through the environment (defaults in brackets):
#   EPISODES [50]   rollouts per task and model      CKPT [data/ckpt]   checkpoints: CKPT/TASK/{dimwam,lingbot-va}
#   OUT [data/eval/suite]   evaluation dir           SET []   extra `dimwam train --set` assignments, e.g.
#                                                             SET="model.backbone.patch=2" (for both models);
#                                                             the settings of docs/results.md session 5:
#                                                             SET="model.objective.action_history_dropout=1
#                                                             model.objective.skip_video_prob=1 train.steps=6000"
#   WORKERS [2]     rollout processes                LOGS [data/logs]   PRESET [default]
#   DATA [data]     datasets: DATA/pbb for put_back_block (the quickstart's), DATA/TASK for the others
#   REPLAY_ARGS []  more `dimwam replay` options, e.g. "--max-steps 40" for a smoke run
# The datasets are collected and encoded beforehand (the others with --encoder data/pbb/encoder, so that all
# tasks share one latent space; commands in docs/results.md).
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES=${EPISODES:-50}; CKPT=${CKPT:-data/ckpt}; OUT=${OUT:-data/eval/suite}; WORKERS=${WORKERS:-2}
LOGS=${LOGS:-data/logs}; DATA=${DATA:-data}; SET=${SET:-}; REPLAY_ARGS=${REPLAY_ARGS:-}; PRESET=${PRESET:-default}
tasks=("$@"); [ ${#tasks[@]} -gt 0 ] || tasks=(put_back_block swap_blocks rearrange_blocks observe_and_pick_up press_button)
sets=(--preset "$PRESET"); for s in $SET; do sets+=(--set "$s"); done
mkdir -p "$LOGS"
for task in "${tasks[@]}"; do
  data=$DATA/$task; [ "$task" = put_back_block ] && data=$DATA/pbb
  echo "== $task ($data) $(date -u +%FT%TZ)"
  OMP_NUM_THREADS=1 dimwam train "$data" --out "$CKPT/$task/dimwam" --resume "${sets[@]}" \
    > "$LOGS/suite_train_${task}_dimwam.log" 2>&1 &
  a=$!
  OMP_NUM_THREADS=1 dimwam train "$data" --out "$CKPT/$task/lingbot-va" --memory none --resume "${sets[@]}" \
    > "$LOGS/suite_train_${task}_lingbot-va.log" 2>&1 &
  b=$!
  wait $a; wait $b
  OMP_NUM_THREADS=1 dimwam replay "$CKPT/$task/lingbot-va" "$CKPT/$task/dimwam" --task "$task" \
    --episodes "$EPISODES" --workers "$WORKERS" --out "$OUT" $REPLAY_ARGS 2>&1 | tee "$LOGS/suite_replay_${task}.log"
done
echo "== done $(date -u +%FT%TZ): $OUT/results.md"
