#!/usr/bin/env bash
# Protocol 2.2's sweep (docs/benchmark.md, "Protocol 2"), one slice (task, condition, seed, all its methods) after
# another in the pre-registered order: seed 1 on every cell, then 2, then 3; the protocol tasks before the single
# tasks. Each slice skips its finished runs and resumes an interrupted one from its checkpoint, so the script goes on
# where it stopped, on this machine or, with results/, on another (which may build a draw with other bits: 2.2).
# After each slice the tables in results/benchmark_v2_<condition> are rebuilt over every cell of the protocol (a cell
# names the seeds it has while some are missing).
# Usage: bash scripts/protocol2_sweep.sh          (the sweep, then the tables)
#        bash scripts/protocol2_sweep.sh report   (the tables alone, from the runs kept in results/)
#        bash scripts/protocol2_sweep.sh land     (after stopping a slice: its finished runs into results/, the tables)
#        bash scripts/protocol2_sweep.sh drain    (the running runs finish and land, no other starts, the sweep ends)
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}

PROTOCOL_TASKS=(pipetting_protocol_wide_tolerances sample_run)
SINGLE_TASKS=(petri_dish_delidding_tight_grasp centrifuge_tube_loading liquid_transfer_wide_tube tip_attachment)
MAIN_METHODS=(ours hil_conrft ours_default hg_dagger)  # at seeds 1-3 on every task
STOP_FILE=outputs/protocol2_sweep.stop  # a run's checkpoint is in outputs/, which a new machine does not have
SETTINGS=(--budget paper --artefacts-per-seed --artefacts-dir outputs/pipeline_v2 --pipeline.wrist-pixels 64
  --workers 2 --threads 1 --stop-file "$STOP_FILE" --allow-rebuilt-draws)  # 2.2: a slice goes on on any machine

slice() {  # condition task seed methods...
  local condition=$1 task=$2 seed=$3
  shift 3
  echo "== protocol 2.2: $task, $condition, seed $seed: $* ($(date -u +%FT%TZ))"
  .venv/bin/python recipes/benchmark.py "${SETTINGS[@]}" --condition "$condition" --tasks "$task" --seeds "$seed" \
    --methods "$@" --output-dir "outputs/benchmark_v2_$condition" --keep-dir "results/benchmark_v2_$condition"
}

# every planned cell of each condition
BUDGETED_CELLS=(--tasks "${PROTOCOL_TASKS[@]}" "${SINGLE_TASKS[@]}"
  --methods "${MAIN_METHODS[@]}" hil_serl ours_wo_ke ours_default_wo_stage)
ASSISTED_CELLS=(--tasks "${PROTOCOL_TASKS[@]}" --methods "${MAIN_METHODS[@]}" hil_serl ours_wo_ke)

table() {  # condition, then benchmark.py's folder flags: the condition's table over every planned cell
  local condition=$1
  local -n cells=${condition^^}_CELLS
  shift
  .venv/bin/python recipes/benchmark.py "${SETTINGS[@]}" --condition "$condition" --report-only --seeds 1 2 3 \
    "${cells[@]}" "$@"
}

drained() {
  [[ -e $STOP_FILE ]] && echo "== protocol 2.2: $STOP_FILE exists, the sweep ends ($(date -u +%FT%TZ))"
}

report() {  # both conditions' tables, from the kept runs
  table budgeted --output-dir results/benchmark_v2_budgeted
  table assisted --output-dir results/benchmark_v2_assisted
}

case ${1:-} in
  report)
    report
    exit
    ;;
  land)  # a slice copies each run into results/ as it ends; a stopped slice's table is rebuilt this way
    for condition in budgeted assisted; do
      table "$condition" --output-dir "outputs/benchmark_v2_$condition" --keep-dir "results/benchmark_v2_$condition"
    done
    report
    exit
    ;;
  drain)
    mkdir -p outputs && touch "$STOP_FILE"
    echo "$STOP_FILE made: the sweep starts no other run; its running ones finish and land in results/"
    exit
    ;;
esac
rm -f "$STOP_FILE"
for seed in 1 2 3; do
  extra=()  # HIL-SERL and w/o KE at seeds 1-2, on the protocol tasks
  if ((seed <= 2)); then extra=(hil_serl ours_wo_ke); fi
  for task in "${PROTOCOL_TASKS[@]}"; do
    for condition in budgeted assisted; do
      drained && exit
      slice "$condition" "$task" "$seed" "${MAIN_METHODS[@]}" "${extra[@]}"
      report
    done
  done
  for task in "${SINGLE_TASKS[@]}"; do
    probe=()  # the reward issue's probe: the default without the stage input, liquid transfer, seeds 1-2
    if [[ $task == liquid_transfer_wide_tube ]] && ((seed <= 2)); then probe=(ours_default_wo_stage); fi
    drained && exit
    slice budgeted "$task" "$seed" "${MAIN_METHODS[@]}" "${probe[@]}"
    report
  done
done
