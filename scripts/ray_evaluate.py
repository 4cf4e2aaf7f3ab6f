#!/usr/bin/env python3
"""Sharded `powerbev evaluate` on a Ray cluster: one Ray task per shard, each calling the
`powerbev` binary with `--shard I/N --state STATE_DIR/shard-I.json --skip-existing`, then one
`powerbev evaluate --merge` of the states, whose JSON equals one unsharded run.

The binary, the dataset and STATE_DIR must be at the same paths on every node (a shared file
system). A failed or preempted task is retried by Ray and resumes from its state file.

    python scripts/ray_evaluate.py --address auto --shards 8 --binary /shared/powerbev \\
        --state-dir /shared/eval-states -- \\
        --nuscenes /data/nuscenes --version v1.0-trainval --split val --weights powerbev.safetensors

Without --address a local Ray instance is started (the machine's cores).
"""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path


def shard_command(binary, evaluate_args, index, count, state_dir, threads):
    return [
        str(binary),
        "--threads",
        str(threads),
        "evaluate",
        *evaluate_args,
        "--shard",
        f"{index}/{count}",
        "--state",
        str(Path(state_dir) / f"shard-{index}.json"),
        "--skip-existing",
        "--json",
    ]


def run(binary, evaluate_args, shards, state_dir, address=None, cpus_per_shard=1, threads=None):
    """Runs the shards as Ray tasks and returns the merged report (a dict)."""
    import ray

    threads = threads or cpus_per_shard
    Path(state_dir).mkdir(parents=True, exist_ok=True)
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, log_to_driver=False)

    # The task is self-contained (no import of this file on the workers): it gets its command.
    @ray.remote(num_cpus=cpus_per_shard, max_retries=2)
    def shard(index, cmd):
        import json
        import socket
        import subprocess

        import ray

        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or [""])[-1]
            raise RuntimeError(f"shard {index} on {socket.gethostname()}: exit {p.returncode}: {last}")
        report = json.loads(p.stdout)
        return {"shard": index, "samples": report["samples"],
                "node": ray.get_runtime_context().get_node_id()}

    try:
        cmds = [shard_command(binary, evaluate_args, i, shards, state_dir, threads) for i in range(shards)]
        done = ray.get([shard.remote(i, c) for i, c in enumerate(cmds)])
    finally:
        if started:
            ray.shutdown()
    states = [str(Path(state_dir) / f"shard-{i}.json") for i in range(shards)]
    p = subprocess.run([str(binary), "evaluate", "--json", "--merge", *states],
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"merge: exit {p.returncode}: {p.stderr.strip()}")
    report = json.loads(p.stdout)
    report["ray"] = {"shards": done}
    return report


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--binary", default=os.environ.get("POWERBEV_BIN", "powerbev"))
    ap.add_argument("--shards", type=int, required=True)
    ap.add_argument("--state-dir", required=True)
    ap.add_argument("--address", default=None, help="Ray cluster address (e.g. auto); default: local")
    ap.add_argument("--cpus-per-shard", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="engine threads per shard (default: --cpus-per-shard)")
    ap.add_argument("evaluate_args", nargs=argparse.REMAINDER, help="-- then powerbev evaluate's arguments")
    a = ap.parse_args()
    args = a.evaluate_args[1:] if a.evaluate_args[:1] == ["--"] else a.evaluate_args
    if a.shards < 1:
        ap.error("--shards must be at least 1")
    try:
        report = run(a.binary, args, a.shards, a.state_dir, a.address, a.cpus_per_shard, a.threads)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
