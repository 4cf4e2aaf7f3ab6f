#!/usr/bin/env python3
"""Runs `powerbev bench` for several binaries x weight files, interleaved round by round (the
machines are shared and noisy), and prints the median over rounds of each cell as JSON lines.

Usage: tools/bench_matrix.py --bin NAME=PATH [--bin ...] --weights NAME=FILE [--weights ...]
       [--rounds 3] [--runs 3] [--threads 2] [--extra NAME=ARGS ...]

`--extra NAME=ARGS` adds, for every binary, a variant run with those extra arguments (e.g.
`--extra ieee=--keep-subnormals`).
"""
import argparse
import json
import statistics
import subprocess
import sys


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", action="append", required=True)
    ap.add_argument("--weights", action="append", required=True)
    ap.add_argument("--extra", action="append", default=[])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    bins = [b.split("=", 1) for b in a.bin]
    weights = [w.split("=", 1) for w in a.weights]
    extras = [("", "")] + [e.split("=", 1) for e in a.extra]
    cells = {}
    for r in range(a.rounds):
        for wname, wpath in weights:
            for bname, bpath in bins:
                for ename, eargs in extras:
                    cmd = [bpath, "bench", "--weights", wpath, "--runs", str(a.runs),
                           "--threads", str(a.threads), "--json"] + eargs.split()
                    out = subprocess.run(cmd, capture_output=True, text=True)
                    if out.returncode != 0:
                        print(f"{' '.join(cmd)}: {out.stderr.strip()}", file=sys.stderr)
                        continue
                    rep = json.loads(out.stdout)
                    key = (wname, bname + (f" {ename}" if ename else ""))
                    cells.setdefault(key, []).append(rep)
                    print(f"round {r} {key}: forward {rep['forward_ms']['median']:.0f} ms",
                          file=sys.stderr, flush=True)
    for (wname, bname), reps in cells.items():
        def med(f):
            return round(statistics.median(f(x) for x in reps), 1)

        print(json.dumps({
            "weights": wname, "binary": bname, "rounds": len(reps),
            "forward_ms": med(lambda x: x["forward_ms"]["median"]),
            "streaming_frame_ms": med(lambda x: x["streaming_frame_ms"]),
            "encoder_ms": med(lambda x: x["stages_ms"]["encoder"]),
            "lift_splat_ms": med(lambda x: x["stages_ms"]["lift_splat"]),
            "stconv_and_heads_ms": med(lambda x: x["stages_ms"]["stconv_and_heads"]),
            "postprocess_ms": med(lambda x: x["postprocess_ms"]),
        }))


if __name__ == "__main__":
    main()
