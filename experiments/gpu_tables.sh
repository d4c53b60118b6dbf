#!/usr/bin/env bash
# The paper tables on one GPU in two device calls, several processes side by side (XLA compiles on the CPU while
# the other processes keep the GPU busy; memory is not preallocated, so the processes share it).
#
#   experiments/gpu_tables.sh train OUT              # → WORK/runs (policies, summaries), WORK/logs
#   RUNS=runs/tables experiments/gpu_tables.sh evaluate OUT   # → WORK/parts/<ctrl>_<task>_<method>.json
#   experiments/gpu_tables.sh both OUT               # train and evaluate, one process chain per method
#   then, on any machine: tar xzf OUT/tables.tgz -C X && python experiments/paper_tables.py table --task hover \
#       --runs X/runs --parts X/parts
#
# Everything is written under WORK (default /tmp/gpu_tables, kept while the machine stays warm) and packed, without
# checkpoints, into the one file OUT/tables.tgz at the end: the device tool returns only a limited number of files.
# Keep to 3–4 processes per call where REFORMA trains (10 processes made its compiles take 240 s + 140 s), and set
# JAX_COMPILATION_CACHE_DIR to a carried folder to reuse compiled programs across calls.
#
# Knobs (environment): TASKS ("hover gate"), METHODS (both/evaluate: "ppo rarl rolah reforma reforma-n"),
# CONTROLLER (parity), SEEDS (10), STEPS (2e7), ADAPT (3e6),
# ADV_ITERS (40), LIMIT_S (wall limit of the whole script, 580: evaluation is stopped with SIGTERM there and keeps
# the conditions it finished), DEADLINE_S (train: start no method after, 330).
set -u
stage=$1 out=$2
tasks=${TASKS:-"hover gate"}
ctrl=${CONTROLLER:-parity}
export XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
common=(--controller "$ctrl" --seeds "${SEEDS:-10}" --steps "${STEPS:-2e7}" --adapt-steps "${ADAPT:-3e6}"
        --adv-iters "${ADV_ITERS:-40}" ${EXTRA:-})  # EXTRA: more paper_tables options, e.g. "--preset tiny"
work=${WORK:-/tmp/gpu_tables}
mkdir -p "$out" "$work/logs" "$work/parts"
end=$(( $(date +%s) + ${LIMIT_S:-580} ))
left() { echo $(( end - $(date +%s) )); }
pids=()
for t in $tasks; do
  if [ "$stage" = train ]; then
    for g in ppo,rarl,rolah reforma reforma-n; do
      timeout -s TERM -k 20 "$(left)" python experiments/paper_tables.py train --task "$t" --methods "$g" "${common[@]}" \
        --keep "$work/runs" --deadline-s "${DEADLINE_S:-330}" > "$work/logs/train_${ctrl}_${t}_${g//,/_}.log" 2>&1 &
      pids+=($!)
    done
  elif [ "$stage" = both ]; then  # one process chain per method: train, then evaluate until the deadline
    for m in ${METHODS:-ppo rarl rolah reforma reforma-n}; do
      ( timeout -s TERM -k 20 "$(left)" python experiments/paper_tables.py train --task "$t" --methods "$m" \
          "${common[@]}" --keep "$work/runs" &&
        timeout -s TERM -k 20 "$(left)" python experiments/paper_tables.py evaluate --task "$t" --methods "$m" \
          "${common[@]}" --runs "$work/runs" --part "$work/parts/${ctrl}_${t}_${m}.json"
      ) > "$work/logs/both_${ctrl}_${t}_${m}.log" 2>&1 &
      pids+=($!)
    done
  else
    for m in ${METHODS:-ppo rarl rolah reforma reforma-n}; do
      timeout -s TERM -k 20 "$(left)" python experiments/paper_tables.py evaluate --task "$t" --methods "$m" "${common[@]}" \
        --runs "${RUNS:-$work/runs}" --part "$work/parts/${ctrl}_${t}_${m}.json" \
        > "$work/logs/eval_${ctrl}_${t}_${m}.log" 2>&1 &
      pids+=($!)
    done
  fi
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv 2>/dev/null
tail -n 3 "$work"/logs/*.log
tar czf "$out/tables.tgz" -C "$work" --exclude='checkpoints*' logs parts $( [ -d "$work/runs" ] && echo runs )
exit $rc
