#!/usr/bin/env python3
"""The CPU runtimes a user would pick instead of powerbev, timed on upstream's model: the encoder
(six images 224x480 -> depth softmax + context, i.e. one streaming step's lift, without the outer
product that powerbev fuses into the splat) and the STconv + heads (3 frames of 200x200 BEV
features -> segmentation + flow), in torch eager, ONNX Runtime and OpenVINO (f32, and bf16 via
INFERENCE_PRECISION_HINT), with the output error of each against torch f32. Prints one JSON line.

  tools/peer_bench.py --upstream PATH/TO/PowerBEV --weights W.safetensors [--runs 3] [--threads 2]
                      [--save-io STAGES.safetensors] [--skip-autocast]

--save-io: the stages' inputs and every runtime's outputs (torch f32 and bf16 autocast, ONNX
Runtime, OpenVINO f32 and bf16), for `cargo run --release --example stage_accuracy -- W STAGES`,
which runs powerbev's f32 and bf16 on the same inputs and compares all of them to torch f32.

--weights: the file `powerbev bench --weights` times too (e.g. target/bench-weights/*.safetensors
from scripts/bench-side-by-side.sh), so both sides run the same network. Needs torch,
efficientnet_pytorch, safetensors, onnx, onnxruntime, openvino (PyPI); none of it is needed by the
engine or its tests.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from upstream_bench import config, load_weights, stub_missing, synthetic_inputs, use_upstream_package  # noqa: E402


def median_ms(f, runs):
    f()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t0) * 1e3)
    return round(statistics.median(ts), 1)


def rel_l2(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def upstream_model(upstream, weights, threads):
    """(torch, upstream's PowerBEV (long config, eval) with `weights`, the encoder-stage module
    class): the model the peers run, ready to export."""
    use_upstream_package(upstream)
    stub_missing()
    import torch
    from efficientnet_pytorch import EfficientNet

    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))
    from powerbev.models.powerbev import PowerBEV

    torch.set_num_threads(threads)
    model = PowerBEV(config("long")).eval()
    load_weights(torch, model, weights)
    # The memory-efficient swish is a custom autograd function ONNX cannot export.
    model.encoder.backbone.set_swish(memory_efficient=False)

    class Lift(torch.nn.Module):
        def __init__(self, enc):
            super().__init__()
            self.enc = enc

        def forward(self, x):
            x = self.enc.depth_layer(self.enc.get_features(x))
            return x[:, : self.enc.D].softmax(dim=1), x[:, self.enc.D : self.enc.D + self.enc.C]

    return torch, model, Lift


def stage_modules(torch, model, Lift):
    """{stage name: (module, input)}: the encoder on one timestep's six images, the STconv +
    heads on 3 frames of BEV features with the ego-pose channels (70 x 200 x 200)."""

    class Predict(torch.nn.Module):
        def __init__(self, stconv):
            super().__init__()
            self.stconv = stconv

        def forward(self, x):
            out = self.stconv(x)
            return out["segmentation"], out["instance_flow"]

    image, *_ = synthetic_inputs(torch)
    return {
        "encoder_6_images": (Lift(model.encoder).eval(), image[0, 0].contiguous()),
        "stconv_and_heads": (Predict(model.stconv).eval(), torch.randn(1, 3, 70, 200, 200, generator=torch.Generator().manual_seed(2))),
    }


def export_onnx(torch, mod, x, path):
    torch.onnx.export(mod, (x,), path, opset_version=17, dynamo=False,
                      input_names=["x"], output_names=["a", "b"])


def ort_session(ort, path, threads, profile_prefix=None):
    """An ONNX Runtime CPU session on `threads` intra-op threads (profiling to
    `profile_prefix` when given)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--save-io")
    # On a CPU without bf16 hardware (no avx512_bf16 / amx_bf16: AMD Zen 3, older Intel) torch
    # emulates bf16 autocast: ~145 s per STconv run on a 2-core EPYC Zen 3, and no one would
    # pick it there.
    ap.add_argument("--skip-autocast", action="store_true")
    a = ap.parse_args()
    torch, model, Lift = upstream_model(a.upstream, a.weights, a.threads)

    stages = stage_modules(torch, model, Lift)
    import onnxruntime as ort
    import openvino as ov

    core = ov.Core()
    report = {"threads": a.threads, "runs": a.runs, "weights": a.weights, "torch": torch.__version__,
              "onnxruntime": ort.__version__, "openvino": ov.__version__, "stages": {}}
    io = {}
    with tempfile.TemporaryDirectory() as d, torch.no_grad():
        for name, (mod, x) in stages.items():
            ref = [t.numpy() for t in mod(x)]
            io[f"{name}.input"] = x.numpy()
            for i, t in enumerate(ref):
                io[f"{name}.torch_f32.{i}"] = t
            r = {"torch_f32_ms": median_ms(lambda: mod(x), a.runs)}

            def autocast():
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return [t.float().numpy() for t in mod(x)]

            if not a.skip_autocast:
                out = autocast()
                r["torch_bf16_autocast_ms"] = median_ms(autocast, a.runs)
                r["torch_bf16_autocast_rel_l2"] = max(rel_l2(o, g) for o, g in zip(out, ref))
                for i, t in enumerate(out):
                    io[f"{name}.torch_bf16_autocast.{i}"] = t
            path = os.path.join(d, f"{name}.onnx")
            export_onnx(torch, mod, x, path)
            sess = ort_session(ort, path, a.threads)
            xn = x.numpy()
            out = sess.run(None, {"x": xn})
            r["onnxruntime_f32_ms"] = median_ms(lambda: sess.run(None, {"x": xn}), a.runs)
            r["onnxruntime_f32_rel_l2"] = max(rel_l2(o, g) for o, g in zip(out, ref))
            for i, t in enumerate(out):
                io[f"{name}.onnxruntime_f32.{i}"] = t
            for prec in ["f32", "bf16"]:
                cm = core.compile_model(path, "CPU", {"INFERENCE_NUM_THREADS": a.threads,
                                                     "INFERENCE_PRECISION_HINT": prec})
                req = cm.create_infer_request()
                req.infer({0: xn})
                out = [req.get_output_tensor(i).data.copy() for i in range(2)]
                r[f"openvino_{prec}_ms"] = median_ms(lambda: req.infer({0: xn}), a.runs)
                r[f"openvino_{prec}_rel_l2"] = max(rel_l2(o, g) for o, g in zip(out, ref))
                for i, t in enumerate(out):
                    io[f"{name}.openvino_{prec}.{i}"] = t
            report["stages"][name] = r
            print(name, r, file=sys.stderr, flush=True)
    if a.save_io:
        from safetensors.numpy import save_file

        save_file({k: np.ascontiguousarray(v, np.float32) for k, v in io.items()}, a.save_io)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
