#!/usr/bin/env bash
# R2 of issue 9 beyond `make demo`'s budget: the Drawer policy of the demo recipe, trained longer,
# on more kitchens, then one DAgger round (EXPERIMENTS.md, session 17, which measured each stage
# on 200 eval-split episodes: demo 47%, base 59.5%, more 64.5%, dagger 71%).
#
#   scripts/r2.sh collect   # the demo's 50 kitchens x 3 noise seeds per task, and 100 more kitchens
#   scripts/r2.sh base      # configs/demo.toml, 8 full epochs -> $OUT/base (measured at 4,520
#                           # steps, before demo.toml sampled the start states 3 times; with them
#                           # 8 epochs are 6,024 steps: the chain is not measured that way)
#   scripts/r2.sh more      # base fine-tuned 3 epochs on all of it (configs/r2_ft.toml) -> $OUT/more
#   scripts/r2.sh dagger    # 50 new kitchens per task driven by `more`, labelled by the expert
#                           # (catch-up chunks), and `more` fine-tuned 3 epochs on everything -> $OUT/dagger
#   scripts/r2.sh dagger2   # the same round from `dagger`, 50 more kitchens -> $OUT/dagger2
#   scripts/r2.sh dagger3   # the same round from `dagger2`, 100 more kitchens -> $OUT/dagger3
#   scripts/r2.sh eval      # each finished run on 50 episodes per task (eval split, seed 1000000)
#   scripts/r2.sh all       # the seven in order
# EXPERIMENTS.md session 18 ran the two later rounds stage by stage (not through this script):
# dagger3 reached 85.5% on 200 eval episodes no run had seen (OpenDrawer 80, CloseDrawer 91).
#
# Every stage can be interrupted and rerun: collection resumes (`fpv collect --resume` keeps the
# tasks it finished), training resumes from its last checkpoint, a finished stage is skipped.
# About 70 min on two threads of this 2-vCPU VM to `dagger` and 2.5-3 h to `dagger3` (the sum of
# the stages as measured).
# Environment: OUT (default runs/r2), FPV (default target/release/fpv, built by
# `cargo build --release --features sim --bin fpv`), JOBS (collect's --jobs, default every core).
# Sizes, for a quick run of the whole chain at another scale (the defaults are the measured
# recipe): DEMOS (kitchens per task and noise seed, 50), MORE (more kitchens per task, 100),
# DAGGER, DAGGER2, DAGGER3 (policy-driven kitchens per task of each round: 50, 50, 100),
# BASE_EPOCHS (8), FT_EPOCHS (the fine-tunes', 3),
# EPISODES (eval episodes per task, 50). The smoke run of the README (2 min 42 s here, beside two study processes):
#   OUT=runs/r2-smoke DEMOS=2 MORE=2 DAGGER=2 DAGGER2=2 DAGGER3=2 BASE_EPOCHS=1 FT_EPOCHS=1 EPISODES=2 scripts/r2.sh all
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
OUT="${OUT:-runs/r2}"
FPV="${FPV:-$ROOT/target/release/fpv}"
export FPV_DEVICE=cpu
stage="${1:-all}"
DEMOS="${DEMOS:-50}" MORE="${MORE:-100}" DAGGER="${DAGGER:-50}" DAGGER2="${DAGGER2:-50}" DAGGER3="${DAGGER3:-100}"
BASE_EPOCHS="${BASE_EPOCHS:-8}" FT_EPOCHS="${FT_EPOCHS:-3}" EPISODES="${EPISODES:-50}"
# The seeds of each collection follow from the sizes: demos from 0, more kitchens after them,
# each DAgger round's after those (the measured recipe: 0-49, 50-149, 150-199, 200-249, 250-349).
MORE_SEED=$DEMOS DAGGER_SEED=$((DEMOS + MORE))
DAGGER2_SEED=$((DAGGER_SEED + DAGGER))
DAGGER3_SEED=$((DAGGER2_SEED + DAGGER2))
# How the demo collects (scripts/demo.sh): train split, the gentle expert, the model's sizes.
COLLECT=(--split train --expert-gain 0.3 --expert-max-action 0.4 --valid-fraction 0 --image-size 64 --points 1024 ${JOBS:+--jobs "$JOBS"})

collect() {
    for k in 0 1 2; do
        "$FPV" collect --group Drawer --demos "$DEMOS" --seed 0 --noise-seed "$k" "${COLLECT[@]}" --out "$OUT/data/demos-n$k" --resume
    done
    "$FPV" collect --group Drawer --demos "$MORE" --seed "$MORE_SEED" "${COLLECT[@]}" --out "$OUT/data/more" --resume
}

demos() { echo "$OUT"/data/demos-n{0,1,2}/*.hdf5; }

# train NAME ARGS...: trains $OUT/NAME, resuming its checkpoint; on a finished run `fpv train
# --resume` trains nothing and succeeds.
train() {
    local name="$1"
    shift
    "$FPV" train "$@" --out "$OUT/$name" --device cpu --resume
}

base() {
    # shellcheck disable=SC2046
    train base --config configs/demo.toml --epochs "$BASE_EPOCHS" --data $(demos)
}

more() {
    # shellcheck disable=SC2046
    train more --config configs/r2_ft.toml --epochs "$FT_EPOCHS" --init "$OUT/base" --data $(demos) "$OUT"/data/more/*.hdf5
}

# round NAME FROM KITCHENS SEED DATA...: FROM drives KITCHENS new kitchens per task (expert
# catch-up labels) into $OUT/data/NAME, then FROM is fine-tuned on DATA and them -> $OUT/NAME.
round() {
    local name="$1" from="$2" kitchens="$3" seed="$4"
    shift 4
    "$FPV" collect --policy "$OUT/$from" --group Drawer --demos "$kitchens" --seed "$seed" "${COLLECT[@]}" --out "$OUT/data/$name" --resume
    train "$name" --config configs/r2_ft.toml --epochs "$FT_EPOCHS" --init "$OUT/$from" --data "$@" "$OUT/data/$name"/*.hdf5
}

# shellcheck disable=SC2046
dagger() { round dagger more "$DAGGER" "$DAGGER_SEED" $(demos) "$OUT"/data/more/*.hdf5; }
# shellcheck disable=SC2046
dagger2() { round dagger2 dagger "$DAGGER2" "$DAGGER2_SEED" $(demos) "$OUT"/data/{more,dagger}/*.hdf5; }
# shellcheck disable=SC2046
dagger3() { round dagger3 dagger2 "$DAGGER3" "$DAGGER3_SEED" $(demos) "$OUT"/data/{more,dagger,dagger2}/*.hdf5; }

evaluate() {
    local name
    for name in base more dagger dagger2 dagger3; do
        if [[ -f "$OUT/$name/model.safetensors" ]]; then
            "$FPV" eval --run "$OUT/$name" --tasks Drawer --episodes "$EPISODES" --split eval --seed 1000000 --device cpu --execute 5 --no-gif
        fi
    done
}

case "$stage" in
    collect) collect ;;
    base) base ;;
    more) more ;;
    dagger) dagger ;;
    dagger2) dagger2 ;;
    dagger3) dagger3 ;;
    eval) evaluate ;;
    all) collect; base; more; dagger; dagger2; dagger3; evaluate ;;
    *) echo "usage: scripts/r2.sh [collect|base|more|dagger|dagger2|dagger3|eval|all]" >&2; exit 2 ;;
esac
