#!/usr/bin/env bash
# `make demo`: collect expert demos for one task group, train the tiny FPV-Net on the CPU for a few
# minutes, evaluate it on unseen (eval-split) kitchens and print the success table.
# Knobs (environment): DEMO_GROUP (Drawer), DEMO_DEMOS (demos per task), DEMO_STEPS (training
# steps), DEMO_EPISODES (eval episodes per task), DEMO_NOISE_SEEDS (differently perturbed demos
# of each kitchen), DEMO_DIR (where data and the run go).
set -euo pipefail
cd "$(dirname "$0")/.."
GROUP=${DEMO_GROUP:-Drawer}
DEMOS=${DEMO_DEMOS:-50}
# 3000 steps since session 22, when the training step got faster (direct shallow convs, the loop
# on a rayon worker): over four training seeds 3000 steps beat 2000 (EXPERIMENTS.md, session 22).
STEPS=${DEMO_STEPS:-3000}
EPISODES=${DEMO_EPISODES:-50}
# Three DART-perturbed demos of each kitchen (--noise-seed 0, 1, 2): EXPERIMENTS.md R0m / R2m.
NOISE_SEEDS=${DEMO_NOISE_SEEDS:-3}
# Epochs of the cosine schedule: 50 kitchens x 3 noise seeds x 2 tasks (all for training) are
# 16,590 samples (OpenDrawer 9,017, CloseDrawer pushed shut in 7,573), plus the first 10 steps of
# each demo twice more (configs/demo.toml's start_repeat) 22,590, 705 full batches an epoch; the 4
# epochs end at step 2,820, before STEPS (with the grasping CloseDrawer demos before session 23:
# 752 batches an epoch, 3000 of 3,008 steps).
# The OpenDrawer demos hold the fusion study's Drawer demos' samples; CloseDrawer's are new.
EPOCHS=${DEMO_EPOCHS:-4}
# The model (configs/demo.toml: the tiny size, point-conditioned fusion; see that file for why).
CONFIG=${DEMO_CONFIG:-configs/demo.toml}
DIR=${DEMO_DIR:-runs/demo}
# Actions executed per 10-action chunk before observing again (EXPERIMENTS.md R0: 5 beat 10).
EXECUTE="--execute ${DEMO_EXECUTE:-5}"
t_build=$(date +%s)
# A plain `cargo build` elsewhere rebuilds target/release/fpv without the simulator: build it with
# the simulator and run a private copy.
cargo build --release --features sim --bin fpv
t_collect=$(date +%s)
mkdir -p "$DIR"
cp "${CARGO_TARGET_DIR:-target}/release/fpv" "$DIR/fpv"
FPV="$DIR/fpv"
export FPV_DEVICE=cpu
mkdir -p "$DIR"
start=$(date +%s)
echo "== 1/3 collect: $DEMOS kitchens per $GROUP task (train split), $NOISE_SEEDS perturbed demos of each, at the model's sizes (64 px, 1024 points of the counter front)"
# The gentle expert (EXPERIMENTS.md R0b/R2): tracking gain 0.3, motion commands capped at 0.4;
# CloseDrawer pushes the drawer shut with the closed hand instead of grasping its handle (session
# 23: the grasp needs the hand on the bar within 6 mm, and the policy missed it by 2-6 cm).
# The counter-front crop (session 27): the clouds hold the drawers, the cabinet fronts and the
# hand, not the fixtures behind them; over four training seeds 79.25% against 74.1% with the whole
# kitchen's cloud (800 paired eval episodes, McNemar p = 0.007; EXPERIMENTS.md, session 27).
COLLECT_ARGS="--group $GROUP --demos $DEMOS --split train --seed 0 --expert-gain 0.3 --expert-max-action 0.4 --expert-approach push --image-size 64 --points 1024 --crop counter --valid-fraction 0 (noise seeds 0..$NOISE_SEEDS)"
if [ -d "$DIR/data" ] && [ "$(cat "$DIR/data/COLLECT_ARGS" 2>/dev/null)" != "$COLLECT_ARGS" ]; then
  # Data from another version of this script (or other knobs), and the run trained on them: kept,
  # moved aside, never reused for this recipe.
  old="$DIR/old-$(date +%Y%m%d-%H%M%S)"
  mkdir -p "$old"
  mv "$DIR/data" "$old/"
  [ -d "$DIR/run" ] && mv "$DIR/run" "$old/"
  echo "   $DIR/data was collected with other settings: moved, with its run, to $old"
fi
if [ ! -d "$DIR/data" ] || [ -z "$(ls "$DIR"/data/*.hdf5 2>/dev/null)" ]; then
  # Each noise seed goes to its own folder first (one file per task), then into data/ as
  # <task>-n<K>.hdf5; a folder left by an interrupted run is collected again.
  for ((k = 0; k < NOISE_SEEDS; k++)); do
    rm -rf "$DIR/collect-n$k"
    $FPV collect --group "$GROUP" --demos "$DEMOS" --split train --seed 0 --noise-seed "$k" --out "$DIR/collect-n$k" --expert-gain 0.3 --expert-max-action 0.4 \
      --expert-approach push --image-size 64 --points 1024 --crop counter --valid-fraction 0
  done
  mkdir -p "$DIR/data"
  for ((k = 0; k < NOISE_SEEDS; k++)); do
    for f in "$DIR/collect-n$k"/*.hdf5; do
      mv "$f" "$DIR/data/$(basename "$f" .hdf5)-n$k.hdf5"
    done
    rmdir "$DIR/collect-n$k"
  done
  echo "$COLLECT_ARGS" > "$DIR/data/COLLECT_ARGS"
else
  echo "   (reusing $DIR/data)"
fi
t_train=$(date +%s)
echo "== 2/3 train: $CONFIG, $STEPS steps on the CPU"
if [ -f "$DIR/run/model.safetensors" ]; then
  $FPV train --config "$CONFIG" --data "$DIR/data" --out "$DIR/run" --device cpu --max-steps "$STEPS" --epochs "$EPOCHS" --resume
else
  $FPV train --config "$CONFIG" --data "$DIR/data" --out "$DIR/run" --device cpu --max-steps "$STEPS" --epochs "$EPOCHS"
fi
t_eval=$(date +%s)
echo "== 3/3 eval: $EPISODES episodes per $GROUP task on unseen kitchens (eval split)"
$FPV eval --run "$DIR/run" --tasks "$GROUP" --episodes "$EPISODES" --split eval --seed 1000000 --device cpu $EXECUTE
t_end=$(date +%s)
echo "wall time per stage: build $(( t_collect - t_build )) s, collect $(( t_train - t_collect )) s, train $(( t_eval - t_train )) s, eval $(( t_end - t_eval )) s; total $(( t_end - t_build )) s"
echo "demo finished in $(( t_end - start )) s after the build; run directory: $DIR/run"
