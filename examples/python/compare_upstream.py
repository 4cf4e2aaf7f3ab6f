#!/usr/bin/env python3
"""The parity check against an exported model, live: build upstream's PowerBEV in torch, run it
and the powerbev engine in-process on the same inputs and weights, print per-tensor differences.

  python examples/python/compare_upstream.py --upstream PATH/TO/PowerBEV \
      --weights ../shared/parity/small_b4.weights.safetensors \
      --case ../shared/parity/small_b4.case.safetensors

--weights: a safetensors state_dict with the config in its metadata (the parity cases' weights,
`powerbev init-weights`, `tools/upstream_bench.py --save-weights`); --case: the inputs (any
parity case of that config); --precision: the engine's (f32 or bf16). Upstream also runs under
torch's bf16 autocast, so a bf16 engine can be compared with it on the same inputs. Needs
torch, efficientnet_pytorch, safetensors and an upstream checkout (EdwardLeeLPZ/PowerBEV v1.2;
nothing of it is copied here).
"""
import argparse
import json
import pathlib
import sys
import time

import numpy as np

import powerbev as ours  # upstream's package has the same name: keep ours as `ours`


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--case", required=True)
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--no-engine", action="store_true", help="upstream f32 vs autocast only")
    a = ap.parse_args()
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "tools"))
    from upstream_bench import use_upstream_package

    use_upstream_package(a.upstream)
    import torch
    from safetensors import safe_open
    from safetensors.numpy import load_file
    from upstream_bench import Node, stub_missing

    stub_missing()
    from efficientnet_pytorch import EfficientNet

    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))
    from powerbev.models.powerbev import PowerBEV  # upstream's

    with safe_open(a.weights, "np") as f:
        cfg = json.loads(f.metadata()["config"])
    model = PowerBEV(Node(cfg)).eval()
    sd = {k.removeprefix("model."): torch.from_numpy(v) for k, v in load_file(a.weights).items()}
    missing, unexpected = model.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    assert not missing, f"upstream model lacks weights: {missing[:5]}"
    c = load_file(a.case)
    x = [c[k] for k in ("image", "intrinsics", "extrinsics", "future_egomotion")]
    with torch.no_grad():
        t0 = time.perf_counter()
        up = model(*[torch.from_numpy(v) for v in x])
        t_up = time.perf_counter() - t0
        # Upstream's splat (index_put) refuses bf16 sources, so autocast covers the conv stages
        # (encoder, STconv + heads) with their outputs back in f32, as powerbev's bf16 does.
        def autocast(forward):
            def run(*args, **kw):
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    y = forward(*args, **kw)
                f32 = lambda t: t.float() if torch.is_tensor(t) and t.is_floating_point() else t
                if isinstance(y, dict):
                    return {k: f32(v) for k, v in y.items()}
                if isinstance(y, (tuple, list)):
                    return type(y)(f32(v) for v in y)
                return f32(y)
            return run

        plain = (model.encoder.forward, model.stconv.forward)
        model.encoder.forward, model.stconv.forward = map(autocast, plain)
        auto = model(*[torch.from_numpy(v) for v in x])
        model.encoder.forward, model.stconv.forward = plain
    runs = {"upstream bf16 autocast": {k: auto[k].float().numpy() for k in ("segmentation", "instance_flow")}}
    t_ours = None
    if not a.no_engine:
        engine = ours.Engine(a.weights, precision=a.precision)
        t0 = time.perf_counter()
        runs[f"powerbev {a.precision}"] = engine.predict(*x)
        t_ours = time.perf_counter() - t0
    for name, out in runs.items():
        for k in ("segmentation", "instance_flow"):
            ref = up[k].numpy()
            d = out[k].astype(np.float64) - ref
            rel = np.linalg.norm(d) / np.linalg.norm(ref)
            print(f"{name:>24} {k:>14}: rel_l2 {rel:.2e}  max_abs {np.abs(d).max():.2e}")
    if t_ours is not None:
        print(f"forward: upstream {t_up * 1e3:.0f} ms, powerbev {t_ours * 1e3:.0f} ms (in-process)")


if __name__ == "__main__":
    main()
