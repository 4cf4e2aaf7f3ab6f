"""The deploy/ recipes' commands, run here as the cluster engines would run them (no Slurm or
Kubernetes here: the variables they set are set by hand, the volumes are folders). Each set of
shards, merged, must equal one unsharded run. Needs POWERBEV_BIN and POWERBEV_PARITY_DIR."""
import json
import os
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POWERBEV_BIN")
PARITY = Path(os.environ.get("POWERBEV_PARITY_DIR", ROOT.parent / "shared" / "parity"))
CASE = PARITY / "nusc_eval"


def one_run():
    p = subprocess.run([BIN, "--threads", "1", "evaluate", "--nuscenes", str(CASE / "nuscenes"),
                        "--version", "v1.0-mini", "--split", "mini_val", "--weights",
                        str(CASE / "eval.weights.safetensors"), "--json"],
                       capture_output=True, text=True, check=True)
    return json.loads(p.stdout)


def clean_env(**kw):
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("SLURM_") and k != "JOB_COMPLETION_INDEX"}
    env.update(kw)
    return env


def test_slurm_array_then_merge(tmp_path):
    assert BIN and Path(BIN).exists(), "set POWERBEV_BIN"
    states = tmp_path / "states"
    common = dict(POWERBEV=BIN, NUSCENES=str(CASE / "nuscenes"),
                  WEIGHTS=str(CASE / "eval.weights.safetensors"), STATES=str(states),
                  VERSION="v1.0-mini", SPLIT="mini_val", SLURM_CPUS_PER_TASK="1")
    # `#SBATCH --array=0-7` is the production range; here an array of 2 (1-2, to exercise MIN).
    for task in ["1", "2"]:
        env = clean_env(SLURM_ARRAY_TASK_ID=task, SLURM_ARRAY_TASK_MIN="1",
                        SLURM_ARRAY_TASK_COUNT="2", **common)
        subprocess.run(["bash", str(ROOT / "deploy/slurm/evaluate.sbatch")], env=env,
                       capture_output=True, text=True, check=True)
    assert sorted(p.name for p in states.iterdir()) == ["shard-0.json", "shard-1.json"]
    p = subprocess.run(["bash", str(ROOT / "deploy/slurm/merge.sbatch")],
                       env=clean_env(POWERBEV=BIN, STATES=str(states)),
                       capture_output=True, text=True, check=True)
    rep = json.loads(p.stdout)
    one = one_run()
    for k in ["samples", "metrics", "sample_tokens"]:
        assert rep[k] == one[k], k


def container(manifest):
    spec = yaml.safe_load((ROOT / "deploy/k8s" / manifest).read_text())
    return spec, spec["spec"]["template"]["spec"]["containers"][0]


def test_kubernetes_indexed_job_then_merge(tmp_path):
    assert BIN and Path(BIN).exists(), "set POWERBEV_BIN"
    spec, c = container("evaluate-job.yaml")
    assert spec["spec"]["completionMode"] == "Indexed"
    n = spec["spec"]["completions"]
    assert f"--num-shards={n}" in c["args"], "--num-shards must equal the Job's completions"
    states = tmp_path / "states"
    states.mkdir()
    # The pods' volumes: /data holds the dataset and the checkpoint, /states the shard states.
    data = tmp_path / "data"
    (data / "checkpoints").mkdir(parents=True)
    (data / "nuscenes").symlink_to(CASE / "nuscenes")
    (data / "checkpoints/powerbev.safetensors").symlink_to(CASE / "eval.weights.safetensors")

    def mapped(a):
        a = a.replace("/data/", f"{data}/").replace("/states/", f"{states}/")
        return a.replace("--version=v1.0-trainval", "--version=v1.0-mini").replace("--split=val", "--split=mini_val")

    cmd = [BIN] + c["command"][1:] + [mapped(a) for a in c["args"]]
    # A Job of 8 completions over mini_val's 2 scenes: 6 pods get no scene (empty states).
    for i in range(n):
        subprocess.run(cmd, env=clean_env(JOB_COMPLETION_INDEX=str(i)), capture_output=True,
                       text=True, check=True)
    _, m = container("merge-job.yaml")
    assert m["command"][:2] == ["sh", "-c"]
    script = m["command"][2].replace("powerbev ", f"{BIN} ").replace("/states/", f"{states}/")
    p = subprocess.run(["sh", "-c", script], capture_output=True, text=True, check=True)
    rep = json.loads(p.stdout)
    one = one_run()
    for k in ["samples", "metrics", "sample_tokens"]:
        assert rep[k] == one[k], k
    assert json.loads((states / "report.json").read_text())["metrics"] == one["metrics"]
