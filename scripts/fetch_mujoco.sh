#!/usr/bin/env bash
# Fetch libmujoco 3.17.0 (the exact version mujoco-rs 7.0.0 needs) from the PyPI wheel.
# Idempotent: does nothing when the library is already unpacked.
# Debian's libmujoco-dev is 2.2.2 and does not link, hence the wheel.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEST="$ROOT/third_party/mujoco"
LIB="$DEST/lib"
VER="3.17.0"

if [[ -f "$LIB/libmujoco.so.$VER" && -L "$LIB/libmujoco.so" ]]; then
    echo "fetch_mujoco: libmujoco $VER already in $LIB"
    exit 0
fi

mkdir -p "$DEST/wheel" "$LIB"
WHEEL="$(ls "$DEST"/wheel/mujoco-"$VER"-*.whl 2>/dev/null | head -n1 || true)"
if [[ -z "$WHEEL" ]]; then
    # `pip download` only fetches a file; it installs nothing, so Debian's
    # externally-managed-environment guard does not apply.
    python3 -m pip download --no-deps --only-binary=:all: \
        --platform manylinux_2_28_x86_64 --python-version 3.11 \
        --implementation cp --abi cp311 "mujoco==$VER" -d "$DEST/wheel"
    WHEEL="$(ls "$DEST"/wheel/mujoco-"$VER"-*.whl | head -n1)"
fi

# A wheel is a zip; python's zipfile avoids depending on the `unzip` package.
python3 - "$WHEEL" "$LIB" "$VER" <<'PY'
import os, sys, zipfile
wheel, lib, ver = sys.argv[1:4]
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        base = os.path.basename(name)
        if not base:
            continue
        if name == f"mujoco/libmujoco.so.{ver}" or name.startswith("mujoco/plugin/"):
            with z.open(name) as src, open(os.path.join(lib, base), "wb") as dst:
                dst.write(src.read())
PY

ln -sf "libmujoco.so.$VER" "$LIB/libmujoco.so"
echo "fetch_mujoco: libmujoco $VER unpacked into $LIB"
