#!/usr/bin/env bash
# R3 of issue 9: one policy for all 24 atomic tasks, the paper's protocol (50 demos per task from
# the train split, one multi-task policy, evaluated on the eval split with 50 episodes per task).
#
#   scripts/r3.sh collect   # 24 x 50 demos of the gentle expert into $OUT/data/<task>.hdf5
#   scripts/r3.sh train     # configs/r3.toml; resumable (MAX_STEPS=N stops after N steps in all)
#   scripts/r3.sh eval      # 50 episodes per task, eval split, in SHARDS shards (default 2) run
#                           # at once and merged; RUN_SHARDS="0 1" runs only those (e.g. half of
#                           # SHARDS=4 in one session, the rest later) and merges once all exist
#   scripts/r3.sh all       # the three in order
#
# Every stage can be interrupted and rerun: collect skips tasks whose file is complete (a file
# appears only when its task is done) and resumes a task's `.partial`; train resumes from its last
# checkpoint; eval reruns its shards. Environment: OUT (default runs/r3), FPV (the binary, default
# target/release/fpv, built by `cargo build --release --features sim --bin fpv`), MAX_STEPS,
# EPISODES (default 50), JOBS (collect's --jobs, default every core), SHARDS, RUN_SHARDS.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT="${OUT:-runs/r3}"
FPV="${FPV:-$ROOT/target/release/fpv}"
EPISODES="${EPISODES:-50}"
stage="${1:-all}"

collect() {
    mkdir -p "$OUT/data"
    for task in $("$FPV" tasks | awk 'NR > 1 { print $1 }'); do
        file="$OUT/data/$task.hdf5"
        if [[ -f "$file" ]]; then
            echo "r3: $task already collected ($file)"
            continue
        fi
        resume=()
        [[ -f "$file.partial" ]] && resume=(--resume)
        "$FPV" collect --task "$task" --demos 50 --split train --seed 0 \
            --expert-gain 0.3 --expert-max-action 0.4 --valid-fraction 0 \
            --image-size 64 --points 1024 ${JOBS:+--jobs "$JOBS"} "${resume[@]}" --out "$file"
    done
}

train() {
    "$FPV" train --config configs/r3.toml --data "$OUT/data" --out "$OUT/run" --device cpu --resume \
        ${MAX_STEPS:+--max-steps "$MAX_STEPS"}
}

evaluate() {
    local shards="${SHARDS:-2}" pids=() i
    local args=(--run "$OUT/run" --tasks all --episodes "$EPISODES" --split eval --seed 1000000 --device cpu --execute 5 --no-gif --out "$OUT/eval")
    mkdir -p "$OUT/eval"
    for i in ${RUN_SHARDS:-$(seq 0 $((shards - 1)))}; do
        "$FPV" eval "${args[@]}" --shard "$i/$shards" > "$OUT/eval-shard-$i-of-$shards.log" 2>&1 &
        pids+=($!)
    done
    for i in "${pids[@]}"; do wait "$i"; done
    for ((i = 0; i < shards; i++)); do
        if [[ ! -f "$OUT/eval/shard-$i-of-$shards.json" ]]; then
            echo "r3: shard $i/$shards not run yet; merge once every shard is there (RUN_SHARDS=...)"
            return 0
        fi
    done
    "$FPV" eval "${args[@]}" --merge
}

case "$stage" in
    collect) collect ;;
    train) train ;;
    eval) evaluate ;;
    all) collect; train; evaluate ;;
    *) echo "usage: scripts/r3.sh [collect|train|eval|all]" >&2; exit 2 ;;
esac
