#!/usr/bin/env bash
# Type-checks the `cuda` feature on a machine without nvcc or a GPU (`cargo check` only: the
# PTX is faked as empty files, so nothing here can run on a GPU). Catches CUDA-side code that
# a CPU-only change broke; the real build is scripts/build-cuda.sh on a GPU machine.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp="${CARGO_TARGET_DIR:-$(pwd)/target/cudacheck}"
fake="$tmp/fake-bin"
mkdir -p "$fake"
cat > "$fake/nvcc" <<'SH'
#!/bin/sh
for a in "$@"; do case "$a" in --version|-V) echo "Cuda compilation tools, release 12.8, V12.8.93"; exit 0;; esac; done
while [ $# -gt 0 ]; do case "$1" in -o|--output-file) shift; mkdir -p "$(dirname "$1")"; : > "$1";; esac; shift; done
SH
chmod +x "$fake/nvcc"
export PATH="$fake:$PATH" NVCC="$fake/nvcc" CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
export CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-12080}" CARGO_TARGET_DIR="$tmp"
# candle-kernels embeds its PTX files: the first pass creates its out dir, then they are faked.
cargo check --features cuda --lib >/dev/null 2>&1 || true
for d in "$tmp"/debug/build/candle-kernels-*/out; do
  [ -f "$d/ptx.rs" ] || continue
  grep -o '"/[a-z_0-9]*\.ptx"' "$d/ptx.rs" | tr -d '"/' | while read -r f; do
    [ -f "$d/$f" ] || : > "$d/$f"
  done
done
cargo check --features cuda --lib
