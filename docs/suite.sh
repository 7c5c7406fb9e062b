#!/usr/bin/env bash
# The experiment of docs/results.md (issue 7), task by task, with the project's own commands only.
#
#   bash docs/suite.sh [TASK...]        # default: the five tasks, in the order below
#
# For each task: DiM-WAM 8x12 and the no-memory baseline (LingBot-VA) trained on the same dataset with the same
# preset (one core each, JOBS at once), then EPISODES closed-loop rollouts of each on the same held-out seeds into
# one OUT, whose results.md is the suite table, and as many handover rollouts (the expert drives up to the
# decision, the policy watches, then acts: issue 23) into HANDOVER_OUT, whose results.md is the handover table.
# Every stage resumes: rerun the same command after an interruption and finished work is kept (trainings continue from their last checkpoint, replay skips the rollouts it has).
# Settings through the environment (defaults in brackets):
#   EPISODES [50]   rollouts per task and model      CKPT [data/ckpt]   checkpoints: CKPT/TASK/<model>
#   OUT [data/eval/suite]   evaluation dir           SET []   extra `dimwam train --set` assignments, e.g.
#                                                             SET="model.backbone.patch=2" (for every model);
#                                                             the settings of docs/notebook.md session 5:
#                                                             SET="model.objective.action_history_dropout=1
#                                                             model.objective.skip_video_prob=1 train.steps=6000"
#   MODELS [lingbot-va dimwam]   the models, each a configuration of one implementation: lingbot-va (no
#                   memory), dimwam (8x12 with progress head), bc (the behaviour-cloning reference, memory-free),
#                   1x32, 4x8, 8x12-noprog; the paper's Table IV
#                   ablation is MODELS="1x32 4x8 dimwam 8x12-noprog" (a dimwam already trained in CKPT is reused)
#   JOBS [2]        trainings at once, across tasks (one core each)
#   TRAIN_NICE [10] the trainings' niceness: a task's rollouts, which start beside the next task's trainings, take
#                   the cores first, so each task's table comes in without waiting for those trainings (the
#                   pool's total time is the same; the rollouts' compute times, logged per rollout, are cleaner)
#   WORKERS [2]     rollout (and collection) processes   LOGS [data/logs] (appended to)   PRESET [default]
#   DATA [data]     datasets: DATA/pbb for put_back_block (the quickstart's), DATA/TASK for the others
#   REPLAY_ARGS []  more `dimwam replay` options, e.g. "--max-steps 40" for a smoke run
#   HANDOVER [decision]   the handover point of the second replay (`dimwam replay --handover`); empty: none
#   HANDOVER_OUT [OUT-handover]   its evaluation dir (handover and full runs are never mixed in one table)
#   PREP [1]        first collect and encode the datasets, each resumed where it was cut off and a no-op where it
#                   is done: DATA/pbb (DEMOS_PBB [50] put_back_block demonstrations), on which the shared encoder is
#                   fitted (DATA/pbb/encoder), and DATA/TASK (DEMOS [120] demonstrations) for every other task, encoded
#                   with it so that all tasks share one latent space; balanced over the memory values (`--balance`):
#                   the default recipe's counts (docs/results.md, "The motor table"; 120 measured for swap_blocks,
#                   taken for the others). PREP=0: the datasets are made beforehand (DATA/TASK encoded), none touched.
set -euo pipefail
cd "$(dirname "$0")/.."
EPISODES=${EPISODES:-50}; CKPT=${CKPT:-data/ckpt}; OUT=${OUT:-data/eval/suite}; WORKERS=${WORKERS:-2}
LOGS=${LOGS:-data/logs}; DATA=${DATA:-data}; SET=${SET:-}; REPLAY_ARGS=${REPLAY_ARGS:-}; PRESET=${PRESET:-default}
MODELS=${MODELS:-lingbot-va dimwam}; JOBS=${JOBS:-2}; TRAIN_NICE=${TRAIN_NICE:-10}
HANDOVER=${HANDOVER-decision}; HANDOVER_OUT=${HANDOVER_OUT:-$OUT-handover}
PREP=${PREP:-1}; DEMOS=${DEMOS:-120}; DEMOS_PBB=${DEMOS_PBB:-50}
tasks=("$@"); [ ${#tasks[@]} -gt 0 ] || tasks=(put_back_block swap_blocks rearrange_blocks observe_and_pick_up press_button)
sets=(); for s in $SET; do sets+=(--set "$s"); done
model_args() {  # the `dimwam train` options that make each model: the preset's own memory, or one of its variants
  case $1 in
    dimwam) echo "--preset $PRESET" ;; lingbot-va|1x32|4x8|8x12-noprog) echo "--preset $PRESET/$1" ;;
    bc) echo "--preset $PRESET --model bc" ;;
    *) echo "docs/suite.sh: unknown model '$1' in MODELS (lingbot-va dimwam bc 1x32 4x8 8x12-noprog)" >&2; exit 2 ;;
  esac
}
for m in $MODELS; do model_args "$m" > /dev/null; done
mkdir -p "$LOGS"
dataset() {  # task: the task's dataset dir
  if [ "$1" = put_back_block ]; then echo "$DATA/pbb"; else echo "$DATA/$1"; fi
}
prep() {  # task episodes encode-options...: collect (resumed) and encode one task's dataset, logged per task
  local task=$1 n=$2 dir; dir=$(dataset "$1"); shift 2
  echo "== $task: dataset $dir, $n demonstrations $(date -u +%FT%TZ)"
  { dimwam collect --task "$task" --episodes "$n" --balance --workers "$WORKERS" --out "$dir" --resume &&
    dimwam encode "$dir" --preset "${PRESET%%/*}" "$@"; } >> "$LOGS/suite_data_$task.log" 2>&1 ||
    { echo "docs/suite.sh: the dataset of $task failed, see $LOGS/suite_data_$task.log" >&2; exit 1; }
}
if [ "$PREP" = 1 ]; then
  prep put_back_block "$DEMOS_PBB"  # fits the shared encoder, DATA/pbb/encoder
  for task in "${tasks[@]}"; do
    [ "$task" = put_back_block ] || prep "$task" "$DEMOS" --encoder "$DATA/pbb/encoder"
  done
fi
# One pool of JOBS trainings spans the tasks: the next training starts as soon as a core frees up, also when it is
# the next task's (the trainings of a task take unequal times: waiting for both idled a core). A task's rollouts
# start as soon as its own trainings are done, beside whatever still trains; replays run one at a time (flock),
# since they write one OUT.
declare -A task_of=() left=() ckpts=()
running=() replays=() failed=()
rollouts() {  # task log-name replay-options...: the task's models' rollouts, logged to LOGS/suite_<log-name>_<task>.log
  local task=$1 name=$2; shift 2
  echo "== $task: $name $(date -u +%FT%TZ)"
  # shellcheck disable=SC2086
  OMP_NUM_THREADS=1 dimwam replay ${ckpts[$task]} --task "$task" --episodes "$EPISODES" --workers "$WORKERS" "$@" \
    $REPLAY_ARGS 2>&1 | tee -a "$LOGS/suite_${name}_$task.log"
}
replay() {  # task: the rollouts of the task's models, full then handover, in the background, one replay at a time
  (
    flock 9
    rollouts "$1" replay --out "$OUT"
    [ -z "$HANDOVER" ] || rollouts "$1" handover --handover "$HANDOVER" --out "$HANDOVER_OUT"
  ) 9> "$LOGS/.suite_replay.lock" &
  replays+=($!)
}
reap() {  # wait for one training; the last of a task starts the task's replay
  local pid rc=0 task p rest=()
  wait -n -p pid "${running[@]}" || rc=$?
  for p in "${running[@]}"; do [ "$p" = "$pid" ] || rest+=("$p"); done
  running=("${rest[@]}"); task=${task_of[$pid]}
  if [ "$rc" -ne 0 ]; then
    echo "docs/suite.sh: a training of $task failed (exit $rc), see $LOGS/suite_train_${task}_*.log" >&2
    failed+=("$task"); left[$task]=-1  # no replay for this task
  elif [ "${left[$task]}" -gt 0 ]; then
    left[$task]=$((left[$task] - 1))
    [ "${left[$task]}" -gt 0 ] || replay "$task"
  fi
}
for task in "${tasks[@]}"; do
  data=$(dataset "$task")
  left[$task]=$(wc -w <<< "$MODELS"); ckpts[$task]=""
  for m in $MODELS; do
    while [ "${#running[@]}" -ge "$JOBS" ]; do reap; done
    [ -n "${ckpts[$task]}" ] || echo "== $task ($data) $(date -u +%FT%TZ)"
    log=$LOGS/suite_train_${task}_$m.log  # appended to: a resumed training's log keeps the earlier runs
    # on a line of its own, also after a killed training's last progress-bar line (which ends without a newline)
    printf '\n== %s dimwam train %s --out %s %s --resume %s\n' "$(date -u +%FT%TZ)" "$data" "$CKPT/$task/$m" \
      "$(model_args "$m")" "${sets[*]}" >> "$log"
    # shellcheck disable=SC2046
    OMP_NUM_THREADS=1 nice -n "$TRAIN_NICE" dimwam train "$data" --out "$CKPT/$task/$m" $(model_args "$m") --resume \
      "${sets[@]}" >> "$log" 2>&1 &
    running+=($!); task_of[$!]=$task; ckpts[$task]+=" $CKPT/$task/$m"
  done
done
while [ "${#running[@]}" -gt 0 ]; do reap; done
rc=0; for p in "${replays[@]}"; do wait "$p" || rc=$?; done
[ ${#failed[@]} -eq 0 ] || { echo "docs/suite.sh: no rollouts for ${failed[*]}: a training failed" >&2; exit 1; }
[ "$rc" -eq 0 ] || { echo "docs/suite.sh: a replay failed (exit $rc), see $LOGS/suite_{replay,handover}_*.log" >&2
                     exit "$rc"; }
echo "== done $(date -u +%FT%TZ): $OUT/results.md${HANDOVER:+, $HANDOVER_OUT/results.md}"
