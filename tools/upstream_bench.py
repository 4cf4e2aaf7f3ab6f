#!/usr/bin/env python3
"""Times the upstream PowerBEV PyTorch model on this machine, for side-by-side comparison with
`powerbev bench` (same config, same input sizes, random weights, eval mode).

Usage: tools/upstream_bench.py --upstream PATH/TO/PowerBEV [--preset long|short] [--runs 5]
       [--threads 2] [--json] [--init default|calibrated] [--seed 0]
       [--save-weights W.safetensors | --weights W.safetensors]

Weights: upstream's own initialisation (`--init default`), or that initialisation with every batch
norm calibrated on the bench inputs and then perturbed (`--init calibrated`, the way the shared
parity cases were randomised, so every layer does real work). `--save-weights` writes exactly the
weights this run times (the state_dict names, the config in the metadata) so `powerbev bench
--weights` times the same network; `--weights` times a file instead (e.g. `powerbev init-weights`).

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


def use_upstream_package(path):
    """Makes `import powerbev` find upstream's package at `path`: it is a namespace package (no
    __init__.py), which an installed regular package of the name (this project's Python module)
    would shadow."""
    import pathlib

    sys.path.insert(0, path)
    for name in [m for m in sys.modules if m == "powerbev" or m.startswith("powerbev.")]:
        del sys.modules[name]
    pkg = types.ModuleType("powerbev")
    pkg.__path__ = [str(pathlib.Path(path) / "powerbev")]
    sys.modules["powerbev"] = pkg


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


def calibrate_and_perturb(torch, model, inputs, seed):
    """Batch-norm statistics from one pass over the inputs, then every BN perturbed."""
    g = torch.Generator().manual_seed(seed + 1)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average: one pass gives the batch statistics
    model.train()
    with torch.no_grad():
        model(*inputs)
    model.eval()
    with torch.no_grad():
        for m in bns:
            c = m.num_features
            u = lambda: torch.rand(c, generator=g)
            m.weight.mul_(0.75 + 0.5 * u())
            m.bias.add_(0.1 * torch.randn(c, generator=g))
            m.running_mean.add_(0.1 * m.running_var.sqrt() * torch.randn(c, generator=g))
            m.running_var.mul_(0.75 + 0.5 * u())


def save_weights(model, cfg, path):
    from safetensors.torch import save_file

    sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()
          if v.is_floating_point() and k not in ("frustum",)}
    save_file(sd, path, metadata={"config": json.dumps(cfg)})


def load_weights(torch, model, path):
    from safetensors.torch import load_file

    sd = load_file(path)
    if any(k.startswith("model.") for k in sd):
        sd = {k[len("model."):]: v for k, v in sd.items() if k.startswith("model.")}
    missing, unexpected = model.load_state_dict(sd, strict=False)
    # Buffers the model computes from its config, not weights.
    derived = ("frustum", "bev_resolution", "bev_start_position", "bev_dimension")
    missing = [k for k in missing if not k.endswith("num_batches_tracked") and k not in derived]
    if missing or unexpected:
        sys.exit(f"{path}: missing {missing[:5]}..., unexpected {unexpected[:5]}...")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--preset", default="long", choices=["long", "short"])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--init", default="default", choices=["default", "calibrated"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", help="time these weights (safetensors) instead of an init")
    ap.add_argument("--save-weights", help="write the timed weights to this safetensors file")
    a = ap.parse_args()
    use_upstream_package(a.upstream)
    stub_missing()
    import torch
    from efficientnet_pytorch import EfficientNet

    # No network here: build the backbone without downloading pretrained weights.
    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))
    from powerbev.models.powerbev import PowerBEV
    from powerbev.utils.instance import predict_instance_segmentation

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    cfg = config(a.preset)
    model = PowerBEV(cfg).eval()
    image, intr, ext, ego = synthetic_inputs(torch)
    if a.weights:
        load_weights(torch, model, a.weights)
    elif a.init == "calibrated":
        calibrate_and_perturb(torch, model, (image, intr, ext, ego), a.seed)
    if a.save_weights:
        save_weights(model, cfg, a.save_weights)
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
         "threads": a.threads, "runs": a.runs, "torch": torch.__version__,
         "weights": a.weights or f"init {a.init}, seed {a.seed}"}
    print(json.dumps(r) if a.json else json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
