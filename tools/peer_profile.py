#!/usr/bin/env python3
"""Where ONNX Runtime spends the encoder's time, block by block: exports upstream's encoder (six
images 224x480 -> depth softmax + context, as tools/peer_bench.py does) and runs it in ONNX
Runtime with its profiler on, then sums the node times per MBConv block (`_blocks.N`), the
stem, the upsampling layer and the depth head (the layout reorders ONNX Runtime inserts are
listed apart). Prints one JSON object: ms per run for each, and per operator type.

  tools/peer_profile.py --upstream PATH/TO/PowerBEV --weights W.safetensors [--runs 4] [--threads 2]

Side by side with powerbev: the engine's per-stage figures come from `powerbev bench`; for a
per-block comparison time the same blocks in the engine (docs/performance.md says how the
figures there were taken). Needs torch, efficientnet_pytorch, safetensors, onnx, onnxruntime.
"""
import argparse
import collections
import json
import os
import re
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peer_bench import export_onnx, ort_session, upstream_model  # noqa: E402
from upstream_bench import synthetic_inputs  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch, model, Lift = upstream_model(a.upstream, a.weights, a.threads)
    import onnxruntime as ort

    image, *_ = synthetic_inputs(torch)
    x = image[0, 0].contiguous()
    with tempfile.TemporaryDirectory() as d, torch.no_grad():
        path = os.path.join(d, "encoder.onnx")
        export_onnx(torch, Lift(model.encoder).eval(), x, path)
        sess = ort_session(ort, path, a.threads, profile_prefix=os.path.join(d, "ort"))
        xn = x.numpy()
        sess.run(None, {"x": xn})  # warm-up, counted out below
        for _ in range(a.runs):
            sess.run(None, {"x": xn})
        with open(sess.end_profiling()) as f:
            events = json.load(f)
    runs = [e for e in events if e.get("cat") == "Session" and e["name"] == "model_run"]
    # Node events after the warm-up run only.
    t0 = runs[0]["ts"] + runs[0]["dur"]
    parts = collections.defaultdict(float)
    ops = collections.defaultdict(float)
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time") or e["ts"] < t0:
            continue
        name = e["name"][: -len("_kernel_time")]
        m = re.search(r"_blocks\.(\d+)", name)
        if m:
            part = f"block_{int(m.group(1)):02d}"
        elif "stem" in name:
            part = "stem"
        elif "upsampling" in name:
            part = "upsampling"
        elif "depth_layer" in name:
            part = "depth_layer"
        elif name.startswith("Reorder"):
            part = "layout_reorders"
        else:
            part = "other"
        parts[part] += e["dur"]
        ops[e["args"].get("op_name", "?")] += e["dur"]
    n = len(runs) - 1
    ms = lambda us: round(us / n / 1000, 2)
    print(json.dumps({
        "runs": n,
        "threads": a.threads,
        "onnxruntime": ort.__version__,
        "total_ms": ms(sum(parts.values())),
        "parts_ms": {k: ms(v) for k, v in sorted(parts.items())},
        "ops_ms": {k: ms(v) for k, v in sorted(ops.items(), key=lambda kv: -kv[1])},
    }, indent=1))


if __name__ == "__main__":
    main()
