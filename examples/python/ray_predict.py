#!/usr/bin/env python3
"""Ray Data over nuScenes-style samples with one powerbev Engine per actor (map_batches).

  python examples/python/ray_predict.py --weights W.safetensors --cases A.safetensors B.safetensors

Each row is a preprocessed sample (a parity case, `predict --save-inputs`'s inputs.safetensors,
or anything with image / intrinsics / extrinsics / future_egomotion); each actor loads the
engine once and predicts a batch of rows; the driver collects the instance counts. Needs
`pip install "ray[data]"`. Run by hand (ray 2.61, a local cluster: two actors, the small_b0 case
twice, 5 instances each); not part of the test suite.
"""
import argparse

import numpy as np


class Predictor:
    def __init__(self, weights, threads):
        import powerbev

        self.engine = powerbev.Engine(weights, threads=threads)

    def __call__(self, batch):
        from safetensors.numpy import load_file

        counts = []
        for path in batch["path"]:
            c = load_file(path)
            out = self.engine.predict(c["image"], c["intrinsics"], c["extrinsics"], c["future_egomotion"])
            counts.append(len(out["trajectories"]))
        return {"path": batch["path"], "instances": np.array(counts)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", required=True)
    ap.add_argument("--cases", nargs="+", required=True)
    ap.add_argument("--actors", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    import ray

    ray.init()
    ds = ray.data.from_items([{"path": p} for p in a.cases])
    out = ds.map_batches(
        Predictor,
        fn_constructor_args=(a.weights, a.threads),
        batch_size=1,
        concurrency=a.actors,
        num_cpus=a.threads,
    )
    for row in out.iter_rows():
        print(row["path"], row["instances"])


if __name__ == "__main__":
    main()
