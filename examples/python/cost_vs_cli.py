#!/usr/bin/env python3
"""What a call costs in-process against shelling out to the CLI, same inputs, same weights, same
run: `Engine.predict` (median of --runs, engine loaded once) vs `powerbev predict --tensors`
(median wall time of --runs processes: start, load, predict, write the outputs).

  python examples/python/cost_vs_cli.py --bin target/release/powerbev \
      --weights W.safetensors --inputs CASE_OR_INPUTS.safetensors [--runs 5] [--threads 2]
"""
import argparse
import statistics
import subprocess
import tempfile
import time

from safetensors.numpy import load_file

import powerbev


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    x = load_file(a.inputs)
    args = [x[k] for k in ("image", "intrinsics", "extrinsics", "future_egomotion")]
    t0 = time.perf_counter()
    engine = powerbev.Engine(a.weights, threads=a.threads)
    load_ms = (time.perf_counter() - t0) * 1e3
    engine.predict(*args)  # warm-up
    inproc = []
    for _ in range(a.runs):
        t0 = time.perf_counter()
        engine.predict(*args)
        inproc.append((time.perf_counter() - t0) * 1e3)
    cli = []
    with tempfile.TemporaryDirectory() as d:
        for i in range(a.runs):
            t0 = time.perf_counter()
            subprocess.run([a.bin, "--threads", str(a.threads), "predict", "--quiet", "--weights",
                            a.weights, "--tensors", a.inputs, "--out", f"{d}/{i}"], check=True)
            cli.append((time.perf_counter() - t0) * 1e3)
    print({"in_process_ms": round(statistics.median(inproc), 1), "engine_load_ms": round(load_ms, 1),
           "cli_ms": round(statistics.median(cli), 1), "runs": a.runs, "threads": a.threads})


if __name__ == "__main__":
    main()
