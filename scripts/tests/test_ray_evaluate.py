"""The Ray recipe on a real (local) Ray cluster: a head and a second node (two raylets, one CPU
each) on this machine, bound to its own address; the mini_val shards run as Ray tasks on both nodes and their merge equals one unsharded
`powerbev evaluate` run. Needs POWERBEV_BIN (the built binary) and POWERBEV_PARITY_DIR."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import ray_evaluate  # noqa: E402

BIN = os.environ.get("POWERBEV_BIN")
PARITY = Path(os.environ.get("POWERBEV_PARITY_DIR", Path(__file__).resolve().parents[3] / "shared" / "parity"))


def eval_args():
    case = PARITY / "nusc_eval"
    return ["--nuscenes", str(case / "nuscenes"), "--version", "v1.0-mini", "--split", "mini_val",
            "--weights", str(case / "eval.weights.safetensors")]


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    import ray

    ray.init(address=c.address, log_to_driver=False)
    yield c
    ray.shutdown()
    c.shutdown()


def test_ray_shards_merge_into_one_run(cluster, tmp_path):
    assert BIN and Path(BIN).exists(), "set POWERBEV_BIN to the built powerbev binary"
    one = subprocess.run([BIN, "--threads", "1", "evaluate", *eval_args(), "--json"],
                         capture_output=True, text=True, check=True)
    one = json.loads(one.stdout)
    rep = ray_evaluate.run(BIN, eval_args(), shards=2, state_dir=tmp_path / "states",
                           address=cluster.address)
    for k in ["samples", "metrics", "sample_tokens"]:
        assert rep[k] == one[k], k
    assert rep["samples"] == 5
    shards = rep["ray"]["shards"]
    assert sorted(s["shard"] for s in shards) == [0, 1]
    assert sum(s["samples"] for s in shards) == 5
    import ray

    assert len({n["NodeID"] for n in ray.nodes() if n["Alive"]}) == 2
    # The state files are the binary's, one per shard.
    for i in range(2):
        st = json.loads((tmp_path / "states" / f"shard-{i}.json").read_text())
        assert st["shard"] == {"index": i, "count": 2}
    # A rerun resumes: every shard's state is complete, nothing is evaluated again.
    again = ray_evaluate.run(BIN, eval_args(), shards=2, state_dir=tmp_path / "states",
                             address=cluster.address)
    assert again["metrics"] == one["metrics"]


def test_a_failing_shard_is_reported(cluster, tmp_path):
    assert BIN and Path(BIN).exists()
    bad = eval_args()[:-1] + [str(tmp_path / "missing.safetensors")]
    with pytest.raises(Exception) as e:
        ray_evaluate.run(BIN, bad, shards=2, state_dir=tmp_path / "states", address=cluster.address)
    assert "missing.safetensors" in str(e.value)
