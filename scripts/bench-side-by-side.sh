#!/usr/bin/env bash
# The README's side-by-side run: upstream PyTorch and powerbev on the SAME weights file, plus the
# engine's own random and peaky-depth weights and the C push path, interleaved round by round on
# one machine. Prints one JSON line per measurement; README quotes the medians over rounds.
#
# Usage: scripts/bench-side-by-side.sh UPSTREAM_CHECKOUT PYTHON [ROUNDS]
#   UPSTREAM_CHECKOUT: EdwardLeeLPZ/PowerBEV v1.2; PYTHON: one with torch + efficientnet_pytorch
#   + safetensors. Writes its weights to target/bench-weights/.
set -euo pipefail
cd "$(dirname "$0")/.."
up=${1:?upstream checkout}; py=${2:?python with torch}; rounds=${3:-3}
bin=target/release/powerbev
cargo build --release --quiet
w=target/bench-weights; mkdir -p "$w"
# Upstream-style weights (upstream's init, batch norms calibrated then perturbed), exported by the
# very script that times them; the engine's own random and peaky-depth weights.
[ -f "$w/upstream.safetensors" ] || "$py" tools/upstream_bench.py --upstream "$up" --runs 1 \
  --init calibrated --save-weights "$w/upstream.safetensors" --json >/dev/null
[ -f "$w/random.safetensors" ] || $bin init-weights --config long --out "$w/random.safetensors"
[ -f "$w/peaky.safetensors" ] || $bin init-weights --config long --peaky-depth --out "$w/peaky.safetensors"
cc -O2 -I include examples/c/bench_push.c -L target/release -lpowerbev \
  -Wl,-rpath,"$PWD/target/release" -lm -o target/bench_push
for r in $(seq "$rounds"); do
  for name in upstream random peaky; do
    echo "{\"round\": $r, \"side\": \"powerbev\", \"weights\": \"$name\", \"bench\": $($bin --threads 2 bench --weights "$w/$name.safetensors" --runs 3 --json)}"
  done
  echo "{\"round\": $r, \"side\": \"upstream\", \"weights\": \"upstream\", \"bench\": $("$py" tools/upstream_bench.py --upstream "$up" --weights "$w/upstream.safetensors" --runs 3 --threads 2 --json 2>/dev/null)}"
  echo "{\"round\": $r, \"side\": \"c_push\", \"weights\": \"upstream\", \"bench\": $(target/bench_push "$w/upstream.safetensors" 3 2)}"
done
