#!/usr/bin/env bash
# The README's peer table: ROUNDS rounds, each running tools/peer_bench.py (torch, ONNX Runtime,
# OpenVINO f32/bf16 on upstream's encoder and STconv + heads) and then `powerbev bench` in f32 and
# in bf16 on the same weights file, 2 threads; then the medians over the rounds, and the bf16
# accuracy of every runtime on the same stage inputs (examples/stage_accuracy).
#   scripts/bench-peers.sh UPSTREAM_CHECKOUT PYTHON [ROUNDS] [WEIGHTS]
# PEER_ARGS: extra tools/peer_bench.py arguments (--skip-autocast on CPUs without bf16 hardware,
# where torch emulates it).
set -euo pipefail
cd "$(dirname "$0")/.."
up=${1:?upstream checkout}; py=${2:?python with torch, onnxruntime, openvino}; rounds=${3:-3}
w=${4:-target/bench-weights/upstream.safetensors}
out=target/peer-rounds; mkdir -p "$out"; rm -f "$out"/*.json
cargo build --release --bin powerbev --example stage_accuracy
for r in $(seq "$rounds"); do
  save=(); [ "$r" = 1 ] && save=(--save-io "$out/stages.safetensors")
  # shellcheck disable=SC2086
  "$py" tools/peer_bench.py --upstream "$up" --weights "$w" --runs 3 --threads 2 "${save[@]}" ${PEER_ARGS:-} \
    > "$out/peer-$r.json" 2>/dev/null
  for p in f32 bf16; do
    target/release/powerbev bench --weights "$w" --runs 3 --threads 2 --precision $p --json \
      > "$out/ours-$p-$r.json"
  done
done
RAYON_NUM_THREADS=2 target/release/examples/stage_accuracy "$w" "$out/stages.safetensors" \
  > "$out/accuracy.json"
"$py" - "$out" "$rounds" <<'PY'
import json, statistics, sys
out, rounds = sys.argv[1], int(sys.argv[2])
med = lambda xs: round(statistics.median(xs), 1)
peers = [json.load(open(f"{out}/peer-{r}.json"))["stages"] for r in range(1, rounds + 1)]
ours = {p: [json.load(open(f"{out}/ours-{p}-{r}.json")) for r in range(1, rounds + 1)] for p in ["f32", "bf16"]}
table = {}
for stage, key in [("encoder_6_images", "encoder"), ("stconv_and_heads", "stconv_and_heads")]:
    row = {k: med([p[stage][k] for p in peers]) for k in peers[0][stage] if k.endswith("_ms")}
    for p in ["f32", "bf16"]:
        row[f"powerbev_{p}_ms"] = med([o["streaming_stages_ms"][key] for o in ours[p]])
    table[stage] = row
for p in ["f32", "bf16"]:
    table[f"powerbev_{p}"] = {k: med([o[k] if k != "forward_ms" else o[k]["median"] for o in ours[p]])
                              for k in ["forward_ms", "streaming_frame_ms", "streaming_raw_frame_ms"]}
table["accuracy"] = json.load(open(f"{out}/accuracy.json"))
print(json.dumps(table, indent=1))
PY
