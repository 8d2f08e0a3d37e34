#!/usr/bin/env bash
# `make test-robomimic`: robomimic 0.3.0 from PyPI loads a freshly collected demo file with its
# own SequenceDataset (default settings, then filter_by_attribute="train" / "valid", the "all"
# cache and seq_length=10) and every sample is compared with what our reader sees
# (examples/demo_json.rs). See scripts/robomimic_check.py for the checks.
#
# The venv `.venv-robomimic/` is made once (a stamp file marks it complete) and reused:
# * torch comes from PyTorch's CPU wheel index when that answers (a ~200 MB wheel). When it does
#   not, the venv gets no torch and the check runs in its torch-free mode: robomimic's loader
#   imports the stand-in of scripts/robomimic_stub, whose Dataset base class is empty and whose
#   every other name raises when called (the loader reads with h5py and numpy; see that module).
#   PyPI's torch wheel would pull the CUDA libraries, ~5.4 GB installed: a CI run once failed on a
#   full disk there. FPV_ROBOMIMIC_TORCH=pypi asks for it anyway.
# * robomimic is installed with --no-deps plus what its dataset loader imports (numpy, h5py, tqdm,
#   termcolor): its other requirements (egl_probe, which needs cmake to build, tensorboard,
#   torchvision, matplotlib, imageio) serve its training scripts and rendering, not the loader.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv-robomimic"
STAMP="$VENV/.complete-robomimic-0.3.0"
CARGO="${CARGO:-cargo}"
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
CPU_INDEX="https://download.pytorch.org/whl/cpu"

if [[ ! -f "$STAMP" ]]; then
    rm -rf "$VENV"
    python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    if [[ "${FPV_ROBOMIMIC_TORCH:-}" == pypi ]]; then
        echo "robomimic_check: torch from PyPI (FPV_ROBOMIMIC_TORCH=pypi; with CUDA libraries, ~5 GB)"
        "$VENV/bin/python" -m pip install -q torch
    elif python3 -c "import urllib.request as u; u.urlopen('$CPU_INDEX/torch/', timeout=10)" 2>/dev/null; then
        echo "robomimic_check: torch from the CPU index $CPU_INDEX"
        "$VENV/bin/python" -m pip install -q torch --index-url "$CPU_INDEX"
    else
        echo "robomimic_check: $CPU_INDEX does not answer; no torch (torch-free mode, scripts/robomimic_stub)"
    fi
    "$VENV/bin/python" -m pip install -q numpy h5py tqdm termcolor
    "$VENV/bin/python" -m pip install -q --no-deps robomimic==0.3.0
    touch "$STAMP"
fi

# A venv without torch gets the stand-in on its path (a venv that has torch never sees it).
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
    export PYTHONPATH="$ROOT/scripts/robomimic_stub${PYTHONPATH:+:$PYTHONPATH}"
fi

$CARGO build --release --features fpvnet/sim --bin fpv --example demo_json
DIR="$(mktemp -d)"
trap 'rm -rf "$DIR"' EXIT
# 11 demos at 32 px: mask/valid gets demo_9, mask/train the other 10.
"$TARGET/release/fpv" collect --task OpenDrawer --demos 11 --seed 0 --image-size 32 --points 256 --out "$DIR/demos.hdf5"
"$TARGET/release/examples/demo_json" "$DIR/demos.hdf5" "$DIR/ours.json"
"$VENV/bin/python" scripts/robomimic_check.py "$DIR/demos.hdf5" "$DIR/ours.json"
