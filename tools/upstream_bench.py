#!/usr/bin/env python3
"""Times the upstream PowerBEV PyTorch model on this machine, for side-by-side comparison with
`powerbev bench` (same config, same input sizes, random weights, eval mode).

Usage: tools/upstream_bench.py --upstream PATH/TO/PowerBEV [--preset long|short] [--runs 5]
       [--threads 2] [--json]

PATH/TO/PowerBEV is a checkout of EdwardLeeLPZ/PowerBEV (v1.2); nothing of it is copied here.
Needs torch and efficientnet_pytorch. torchvision, scipy and pyquaternion are only imported by
modules the forward pass does not use, so they are stubbed when missing.
"""
import argparse
import json
import statistics
import sys
import time
import types


def stub_missing():
    import importlib.util

    def stub(name, **attrs):
        top = name.split(".")[0]
        if top not in sys.modules and importlib.util.find_spec(top) is not None:
            return
        if name in sys.modules:
            return
        m = types.ModuleType(name)
        for k, v in attrs.items():
            setattr(m, k, v)
        sys.modules[name] = m

    class _Normalize:  # torchvision.transforms.Normalize stand-in (unused by the forward pass)
        def __init__(self, *a, **k):
            pass

    for n in ["torchvision", "torchvision.models", "torchvision.models.resnet", "torchvision.transforms"]:
        stub(n)
    if "torchvision" in sys.modules and not hasattr(sys.modules["torchvision"], "__file__"):
        sys.modules["torchvision"].transforms = sys.modules["torchvision.transforms"]
        sys.modules["torchvision.transforms"].Normalize = _Normalize
        sys.modules["torchvision"].models = sys.modules["torchvision.models"]
        sys.modules["torchvision.models"].resnet = sys.modules["torchvision.models.resnet"]
        sys.modules["torchvision.models.resnet"].resnet18 = lambda *a, **k: None
    stub("scipy")
    stub("scipy.optimize", linear_sum_assignment=None)
    if "scipy" in sys.modules and not hasattr(sys.modules["scipy"], "__file__"):
        sys.modules["scipy"].optimize = sys.modules["scipy.optimize"]
    stub("pyquaternion", Quaternion=None)


class Node(dict):
    """Attribute access over a nested dict, like the upstream CfgNode."""

    def __getattr__(self, k):
        v = self[k]
        return Node(v) if isinstance(v, dict) else v


def config(preset):
    bound = 50.0 if preset == "long" else 15.0
    res = 0.5 if preset == "long" else 0.15
    return Node({
        "TIME_RECEPTIVE_FIELD": 3, "N_FUTURE_FRAMES": 4,
        "IMAGE": {"FINAL_DIM": (224, 480)},
        "LIFT": {"X_BOUND": [-bound, bound, res], "Y_BOUND": [-bound, bound, res],
                 "Z_BOUND": [-10.0, 10.0, 20.0], "D_BOUND": [2.0, 50.0, 1.0]},
        "MODEL": {"ENCODER": {"DOWNSAMPLE": 8, "NAME": "efficientnet-b4", "OUT_CHANNELS": 64,
                              "USE_DEPTH_DISTRIBUTION": True},
                  "STCONV": {"LATENT_DIM": 16, "NUM_FEATURES": [16, 24, 32, 48, 64],
                             "NUM_BLOCKS": 3, "INPUT_EGOPOSE": True},
                  "TEMPORAL_MODEL": {"NAME": "temporal_block"}, "SUBSAMPLE": False,
                  "BN_MOMENTUM": 0.1},
        "DATASET": {"NAME": "nuscenes"},
        "SEMANTIC_SEG": {"WEIGHTS": [1.0, 2.0]}, "INSTANCE_FLOW": {"ENABLED": True},
    })


def synthetic_inputs(torch, s=3, n=6, h=224, w=480):
    """The same rig as `powerbev bench`: a ring of outward-looking pinhole cameras."""
    import math
    g = torch.Generator().manual_seed(1)
    image = torch.rand(1, s, n, 3, h, w, generator=g) * 4 - 2
    f = w * 0.8
    k = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    intr = k.expand(1, s, n, 3, 3).clone()
    ext = torch.zeros(1, s, n, 4, 4)
    for c in range(n):
        yaw = c * 2 * math.pi / n
        cy, sy = math.cos(yaw), math.sin(yaw)
        ext[..., c, :, :] = torch.tensor([[sy, 0, cy, cy], [-cy, 0, sy, sy], [0, -1, 0, 1.5], [0, 0, 0, 1.0]])
    ego = torch.tensor([2.0, 0.05, 0, 0, 0, 0.01]).expand(1, s, 6).clone()
    return image, intr, ext, ego


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--preset", default="long", choices=["long", "short"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    sys.path.insert(0, a.upstream)
    stub_missing()
    import torch
    from efficientnet_pytorch import EfficientNet

    # No network here: build the backbone without downloading pretrained weights.
    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))
    from powerbev.models.powerbev import PowerBEV
    from powerbev.utils.instance import predict_instance_segmentation

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = config(a.preset)
    model = PowerBEV(cfg).eval()
    image, intr, ext, ego = synthetic_inputs(torch)
    fwd, perc, pred, post = [], [], [], []
    with torch.no_grad():
        model(image, intr, ext, ego)  # warm-up
        for _ in range(a.runs):
            t0 = time.perf_counter()
            out = model(image, intr, ext, ego)
            fwd.append((time.perf_counter() - t0) * 1e3)
            perc.append(out["perception_time"] * 1e3)
            pred.append(out["prediction_time"] * 1e3)
            t0 = time.perf_counter()
            predict_instance_segmentation(out, spatial_extent=(cfg.LIFT.X_BOUND[1], cfg.LIFT.Y_BOUND[1]))
            post.append((time.perf_counter() - t0) * 1e3)
    r = {"forward_ms": statistics.median(fwd), "perception_ms": statistics.median(perc),
         "prediction_ms": statistics.median(pred), "postprocess_ms": statistics.median(post),
         "threads": a.threads, "runs": a.runs, "torch": torch.__version__}
    print(json.dumps(r) if a.json else json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
