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
#   EPISODES [50]   rollouts per task and model      CKPT [data/ckpt]   checkpoints: CKPT/TASK/<model>
#   OUT [data/eval/suite]   evaluation dir           SET []   extra `dimwam train --set` assignments, e.g.
#                                                             SET="model.backbone.patch=2" (for every model);
#                                                             the settings of docs/results.md session 5:
#                                                             SET="model.objective.action_history_dropout=1
#                                                             model.objective.skip_video_prob=1 train.steps=6000"
#   MODELS [lingbot-va dimwam]   the models, each a configuration of one implementation: lingbot-va (no
#                   memory), dimwam (8x12 with progress head), 1x32, 4x8, 8x12-noprog; the paper's Table IV
#                   ablation is MODELS="1x32 4x8 dimwam 8x12-noprog" (a dimwam already trained in CKPT is reused)
#   JOBS [2]        trainings at once (one core each)
#   WORKERS [2]     rollout processes                LOGS [data/logs] (appended to)   PRESET [default]
#   DATA [data]     datasets: DATA/pbb for put_back_block (the quickstart's), DATA/TASK for the others
#   REPLAY_ARGS []  more `dimwam replay` options, e.g. "--max-steps 40" for a smoke run
# The datasets are collected and encoded beforehand (the others with --encoder data/pbb/encoder, so that all
# tasks share one latent space; commands in docs/results.md).
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES=${EPISODES:-50}; CKPT=${CKPT:-data/ckpt}; OUT=${OUT:-data/eval/suite}; WORKERS=${WORKERS:-2}
LOGS=${LOGS:-data/logs}; DATA=${DATA:-data}; SET=${SET:-}; REPLAY_ARGS=${REPLAY_ARGS:-}; PRESET=${PRESET:-default}
MODELS=${MODELS:-lingbot-va dimwam}; JOBS=${JOBS:-2}
tasks=("$@"); [ ${#tasks[@]} -gt 0 ] || tasks=(put_back_block swap_blocks rearrange_blocks observe_and_pick_up press_button)
sets=(--preset "$PRESET"); for s in $SET; do sets+=(--set "$s"); done
model_args() {  # the `dimwam train` options that make each model
  case $1 in
    lingbot-va) echo "--memory none" ;; dimwam) echo "" ;; 1x32|4x8) echo "--memory $1" ;;
    8x12-noprog) echo "--no-progress-head" ;;
    *) echo "docs/suite.sh: unknown model '$1' in MODELS (lingbot-va dimwam 1x32 4x8 8x12-noprog)" >&2; exit 2 ;;
  esac
}
for m in $MODELS; do model_args "$m" > /dev/null; done
mkdir -p "$LOGS"
for task in "${tasks[@]}"; do
  data=$DATA/$task; [ "$task" = put_back_block ] && data=$DATA/pbb
  echo "== $task ($data) $(date -u +%FT%TZ)"
  pids=(); ckpts=()
  for m in $MODELS; do
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
    log=$LOGS/suite_train_${task}_$m.log  # appended to: a resumed training's log keeps the earlier runs
    # on a line of its own, also after a killed training's last progress-bar line (which ends without a newline)
    printf '\n== %s dimwam train %s --out %s %s --resume %s\n' "$(date -u +%FT%TZ)" "$data" "$CKPT/$task/$m" \
      "$(model_args "$m")" "${sets[*]}" >> "$log"
    # shellcheck disable=SC2046
    OMP_NUM_THREADS=1 dimwam train "$data" --out "$CKPT/$task/$m" $(model_args "$m") --resume "${sets[@]}" \
      >> "$log" 2>&1 &
    pids+=($!); ckpts+=("$CKPT/$task/$m")
  done
  for p in "${pids[@]}"; do wait "$p"; done
  OMP_NUM_THREADS=1 dimwam replay "${ckpts[@]}" --task "$task" \
    --episodes "$EPISODES" --workers "$WORKERS" --out "$OUT" $REPLAY_ARGS 2>&1 | tee -a "$LOGS/suite_replay_${task}.log"
done
echo "== done $(date -u +%FT%TZ): $OUT/results.md"
