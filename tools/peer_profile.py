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
from upstream_bench import config, load_weights, stub_missing, synthetic_inputs, use_upstream_package  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    use_upstream_package(a.upstream)
    stub_missing()
    import torch
    from efficientnet_pytorch import EfficientNet

    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))
    from powerbev.models.powerbev import PowerBEV
    import onnxruntime as ort

    torch.set_num_threads(a.threads)
    model = PowerBEV(config("long")).eval()
    load_weights(torch, model, a.weights)
    model.encoder.backbone.set_swish(memory_efficient=False)

    class Lift(torch.nn.Module):
        def __init__(self, enc):
            super().__init__()
            self.enc = enc

        def forward(self, x):
            x = self.enc.depth_layer(self.enc.get_features(x))
            return x[:, : self.enc.D].softmax(dim=1), x[:, self.enc.D : self.enc.D + self.enc.C]

    image, *_ = synthetic_inputs(torch)
    x = image[0, 0].contiguous()
    with tempfile.TemporaryDirectory() as d, torch.no_grad():
        path = os.path.join(d, "encoder.onnx")
        torch.onnx.export(Lift(model.encoder).eval(), (x,), path, opset_version=17, dynamo=False,
                          input_names=["x"], output_names=["a", "b"])
        so = ort.SessionOptions()
        so.intra_op_num_threads = a.threads
        so.inter_op_num_threads = 1
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(d, "ort")
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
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
