#!/usr/bin/env bash
# Builds `powerbev` with the CUDA backend on a machine without a GPU or a system CUDA toolkit.
#
# Only the CUDA 13 wheels on PyPI ship nvcc, so this installs `cuda-toolkit==13.0.*` into a venv
# (about 1.2 GB), completes the toolkit folder (unversioned .so links, a link-time stub of the
# driver library, which no wheel ships), and runs `cargo build --release --features cuda`.
# 13.0 because the GPU machines' driver (580) runs PTX up to CUDA 13.0.
#
#   scripts/build-cuda.sh            # -> target/cuda/release/powerbev (needs libcuda.so.1 at run time)
#   POWERBEV_CUDA_VENV=/path/venv CUDA_COMPUTE_CAP=90 scripts/build-cuda.sh
#
# Environment: POWERBEV_CUDA_VENV (default .cuda-venv in the repo), CUDA_COMPUTE_CAP (default 90:
# H100/H200), extra arguments are passed to cargo (e.g. --example embed).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
VENV="${POWERBEV_CUDA_VENV:-$ROOT/.cuda-venv}"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"

if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
CU="$(echo "$VENV"/lib/python3*/site-packages/nvidia/cu13)"
if [ ! -x "$CU/bin/nvcc" ]; then
  "$VENV/bin/pip" install --quiet 'cuda-toolkit[nvcc,cudart,cccl,cublas,curand,nvrtc]==13.0.*'
  CU="$(echo "$VENV"/lib/python3*/site-packages/nvidia/cu13)"
fi
[ -x "$CU/bin/nvcc" ] || { echo "nvcc not found under $CU" >&2; exit 1; }

# Unversioned names for the linker.
cd "$CU/lib"
for l in cudart cublas cublasLt nvrtc; do
  [ -e "lib$l.so" ] || ln -sf "lib$l.so.13" "lib$l.so"
done
[ -e libcurand.so ] || ln -sf libcurand.so.10 libcurand.so

# Link-time stub of the driver library (soname libcuda.so.1, the real one comes with the
# driver): every cu* entry point cudarc declares, so the link resolves. Never loaded at run time.
if [ ! -e libcuda.so ]; then
  cd "$ROOT"
  cargo fetch --quiet
  SYS="$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.*/src/driver/sys | tail -1)"
  STUB="$(mktemp -d)"
  grep -ohE 'pub unsafe fn cu[A-Za-z0-9_]+' "$SYS"/*.rs | awk '{print $4}' | sort -u \
    | awk '{print "int " $1 "(void) { return 999; }"}' > "$STUB/cuda_stub.c"
  gcc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$CU/lib/libcuda.so" "$STUB/cuda_stub.c"
  rm -rf "$STUB"
fi

export CUDA_HOME="$CU" CUDA_PATH="$CU" NVCC="$CU/bin/nvcc" PATH="$CU/bin:$PATH"
export LIBRARY_PATH="$CU/lib:${LIBRARY_PATH:-}"
cd "$ROOT"
# Its own target dir, so the CPU build in target/ stays as it is.
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$ROOT/target/cuda}"
cargo build --release --features cuda "$@"
echo "built $CARGO_TARGET_DIR/release/powerbev (CUDA, compute capability $CUDA_COMPUTE_CAP)"
