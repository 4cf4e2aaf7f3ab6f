#!/usr/bin/env python3
"""ONNX Runtime, OpenVINO and powerbev on one stage, alternated run by run: the peers' sessions
and powerbev's engine (`examples/stage_profile STAGE PRECISION serve`, one timed run per line on
its stdin) are loaded once, then each round times one run of each, in a random order, a pause
between runs (so no runtime's spinning worker threads eat into the next one's run). On a shared
machine whose speed wanders by 1.5x within a minute, `peer_bench.py` rounds (a minute between
the peers' runs and ours) compare different moments; here the three runs of a round lie within
a few seconds of each other, so the per-round ratio is the steadier figure. Prints one JSON line:
each runtime's median and quartiles, and the median of the per-round ratios of powerbev to the
faster peer of that round.

  tools/interleaved_bench.py --upstream PATH/TO/PowerBEV --weights W.safetensors
                             [--stage encoder|stconv] [--rounds 30] [--threads 2]
                             [--precision f32|bf16] [--binary target/release/examples/stage_profile]

bf16: OpenVINO with INFERENCE_PRECISION_HINT bf16 against powerbev `bf16` (ONNX Runtime stays
f32). Needs what peer_bench.py needs; the binary from `cargo build --release --example
stage_profile`.
"""
import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peer_bench import export_onnx, ort_session, stage_modules, upstream_model  # noqa: E402


def quartiles(xs, digits=1):
    q = statistics.quantiles(xs, n=4)
    m = statistics.median(xs)
    return {"median": round(m, digits), "q25": round(q[0], digits), "q75": round(q[2], digits)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--stage", choices=["encoder", "stconv"], default="encoder")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=["f32", "bf16"], default="f32")
    ap.add_argument("--pause", type=float, default=0.2, help="seconds between runs")
    ap.add_argument("--binary", default="target/release/examples/stage_profile")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if not os.path.exists(a.binary):
        sys.exit(f"{a.binary}: not built (cargo build --release --example stage_profile)")
    torch, model, Lift = upstream_model(a.upstream, a.weights, a.threads)
    name = {"encoder": "encoder_6_images", "stconv": "stconv_and_heads"}[a.stage]
    mod, x = stage_modules(torch, model, Lift)[name]
    import onnxruntime as ort
    import openvino as ov

    xn = x.numpy()
    with tempfile.TemporaryDirectory() as d, torch.no_grad():
        path = os.path.join(d, f"{name}.onnx")
        export_onnx(torch, mod, x, path)
        sess = ort_session(ort, path, a.threads)
        cm = ov.Core().compile_model(path, "CPU", {"INFERENCE_NUM_THREADS": a.threads,
                                                   "INFERENCE_PRECISION_HINT": a.precision})
        req = cm.create_infer_request()
    del model, mod
    env = dict(os.environ, POWERBEV_WEIGHTS=a.weights, RAYON_NUM_THREADS=str(a.threads))
    ours = subprocess.Popen([a.binary, a.stage, a.precision, "serve"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)
    if ours.stdout.readline().strip() != "ready":
        sys.exit(f"{a.binary} did not start serving")

    def powerbev():
        ours.stdin.write("\n")
        ours.stdin.flush()
        return float(ours.stdout.readline())

    def timed(f):
        t0 = time.perf_counter()
        f()
        return (time.perf_counter() - t0) * 1e3

    runs = {
        "onnxruntime_f32": lambda: timed(lambda: sess.run(None, {"x": xn})),
        f"openvino_{a.precision}": lambda: timed(lambda: req.infer({0: xn})),
        f"powerbev_{a.precision}": powerbev,
    }
    for f in runs.values():  # warm-up
        f()
    rng = random.Random(a.seed)
    times = {k: [] for k in runs}
    ratios = []
    for _ in range(a.rounds):
        order = list(runs)
        rng.shuffle(order)
        got = {}
        for k in order:
            time.sleep(a.pause)
            got[k] = runs[k]()
            times[k].append(got[k])
        peers = [v for k, v in got.items() if not k.startswith("powerbev")]
        ratios.append(got[f"powerbev_{a.precision}"] / min(peers))
    ours.stdin.close()
    ours.wait()
    print(json.dumps({
        "stage": name, "rounds": a.rounds, "threads": a.threads, "weights": a.weights,
        "ms": {k: quartiles(v) for k, v in times.items()},
        "ratio_to_faster_peer_per_round": quartiles(ratios, 3),
    }))


if __name__ == "__main__":
    main()
