#!/usr/bin/env bash
# `make bench-vs-torch`: times the policy on fpvnet's CPU backend (criterion, benches/policy.rs)
# and the same networks in PyTorch eager (fpvnet_torch.py) in one run, then prints the ratios.
#
# PyTorch comes from PyPI into .venv-torch/ (git-ignored), made on first use: about 5.4 GB
# with the CUDA wheels PyPI's Linux torch depends on (it does not import without them), ~2 min.
# BENCH_THREADS (default: all cores) sets the threads of both sides (rayon, matrixmultiply, torch):
# on a machine other jobs share, 1 gives numbers that contention distorts less, since torch's
# OpenMP threads spin while they wait for a core.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
VENV=$ROOT/.venv-torch
THREADS=${BENCH_THREADS:-$(nproc)}
TORCH_VERSION=${TORCH_VERSION:-2.15.0}
CARGO=${CARGO:-cargo}

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import torch, fpsample" 2>/dev/null; then
  echo "== making $VENV (torch $TORCH_VERSION, numpy, fpsample from PyPI)"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "torch==$TORCH_VERSION" numpy fpsample
fi

export RAYON_NUM_THREADS=$THREADS MATMUL_NUM_THREADS=$THREADS OMP_NUM_THREADS=$THREADS
echo "== $(date -u +%FT%TZ) $(nproc) cores, $THREADS threads each side, load average: $(cut -d' ' -f1-3 /proc/loadavg)"
grep -m1 'model name' /proc/cpuinfo || true

CRIT=${CARGO_TARGET_DIR:-$ROOT/target}/criterion
echo "== fpvnet: cargo bench ${FEATURES:-} --bench policy (CPU)"
$CARGO bench ${FEATURES:-} --bench policy -- 'Cpu/b(32|8|1_4ddim)$' | grep -E 'time:|^policy' || true

OUT=$(mktemp /tmp/bench-vs-torch.XXXXXX.jsonl)
echo "== PyTorch eager"
PY="$VENV/bin/python benches/reference/fpvnet_torch.py --json $OUT"
$PY --config tiny --what infer --batch 1 --iters 10
$PY --config fpv_mlp --what infer --batch 1 --iters 5
$PY --config tiny --what train --batch 32 --iters 5
$PY --config fpv_mlp --what train --batch 8 --iters 5
echo "== load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
echo
python3 benches/reference/compare.py "$CRIT" "$OUT"
