#!/usr/bin/env python3
"""Exports a golden network case from the upstream PowerBEV code: weights (as a Lightning
checkpoint's state_dict, `model.` prefix, f16 so the fixture stays small) and the inputs,
intermediates and outputs the upstream forward pass produces with them.

Usage: tools/make_golden.py --upstream PATH/TO/PowerBEV --out fixtures/golden_odd
       [--config CONFIG.json] [--seed 3]

The default config deliberately uses shapes the shared cases do not: a 32 x 26 grid (odd sizes
down the STconv pyramid), 7 depth bins, 32 x 64 images, 3 future frames, batch 2. The upstream
package is imported at run time from PATH; nothing of it is copied. Needs torch,
efficientnet_pytorch, safetensors (torchvision/scipy/pyquaternion are stubbed if missing).
Weights are random, batch norms calibrated on the inputs then perturbed (so every layer works),
and rounded to f16 before the reference run, so the f16 file reproduces it exactly.
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import upstream_bench as ub  # noqa: E402  (stubs, config node, synthetic rig)


DEFAULT = {
    "TIME_RECEPTIVE_FIELD": 3, "N_FUTURE_FRAMES": 3,
    "IMAGE": {"FINAL_DIM": [32, 64], "RESIZE_SCALE": 0.3, "TOP_CROP": 46, "ORIGINAL_HEIGHT": 900,
              "ORIGINAL_WIDTH": 1600,
              "NAMES": ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]},
    "LIFT": {"X_BOUND": [-32.0, 32.0, 2.0], "Y_BOUND": [-26.0, 26.0, 2.0], "Z_BOUND": [-10.0, 10.0, 20.0],
             "D_BOUND": [4.0, 45.0, 6.0]},
    "MODEL": {"ENCODER": {"DOWNSAMPLE": 8, "NAME": "efficientnet-b0", "OUT_CHANNELS": 8,
                          "USE_DEPTH_DISTRIBUTION": True},
              "STCONV": {"LATENT_DIM": 8, "NUM_FEATURES": [4, 4, 6, 6, 8], "NUM_BLOCKS": 3, "INPUT_EGOPOSE": True},
              "TEMPORAL_MODEL": {"NAME": "temporal_block"}, "SUBSAMPLE": False, "BN_MOMENTUM": 0.1},
    "DATASET": {"NAME": "nuscenes"}, "SEMANTIC_SEG": {"WEIGHTS": [1.0, 2.0]}, "INSTANCE_FLOW": {"ENABLED": True},
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--upstream", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--config")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--batch", type=int, default=2)
    a = ap.parse_args()
    sys.path.insert(0, a.upstream)
    ub.stub_missing()
    import torch
    from efficientnet_pytorch import EfficientNet
    from safetensors.torch import save_file

    EfficientNet.from_pretrained = classmethod(lambda cls, name, **kw: cls.from_name(name))
    from powerbev.models.powerbev import PowerBEV
    from powerbev.utils.geometry import cumulative_warp_features
    from powerbev.utils.instance import predict_instance_segmentation
    from powerbev.utils.network import pack_sequence_dim, unpack_sequence_dim

    cfg_dict = json.load(open(a.config)) if a.config else DEFAULT
    cfg = ub.Node(cfg_dict)
    torch.manual_seed(a.seed)
    model = PowerBEV(cfg)
    h, w = cfg_dict["IMAGE"]["FINAL_DIM"]
    s = cfg_dict["TIME_RECEPTIVE_FIELD"]
    b = a.batch
    imgs, intr, ext, ego = [], [], [], []
    for i in range(b):
        im, k, e, g = ub.synthetic_inputs(torch, s=s, n=6, h=h, w=w)
        g = g + torch.randn(g.shape) * torch.tensor([0.5, 0.3, 0.02, 0.01, 0.01, 0.03])
        e[..., :3, 3] += torch.randn(e[..., :3, 3].shape) * 0.1
        imgs.append(im + 0.3 * i)
        intr.append(k)
        ext.append(e)
        ego.append(g)
    image, intrinsics, extrinsics, egomotion = (torch.cat(x) for x in (imgs, intr, ext, ego))
    # Calibrate the batch norms on these inputs, then perturb them.
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = 1.0
    model.train()
    with torch.no_grad():
        model(image, intrinsics, extrinsics, egomotion)
    gen = torch.Generator().manual_seed(a.seed + 1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                c = m.num_features
                m.weight.mul_(1 + 0.2 * torch.randn(c, generator=gen))
                m.bias.add_(0.1 * torch.randn(c, generator=gen))
                m.running_mean.add_(0.05 * torch.randn(c, generator=gen) * m.running_var.sqrt())
                m.running_var.mul_(1 + 0.1 * torch.rand(c, generator=gen))
        # f16-representable weights, so the small f16 file reproduces the run exactly.
        # (Network weights only: the frustum and bev_* parameters are geometry, kept float32.)
        for name, p in list(model.named_parameters()) + list(model.named_buffers()):
            if p.is_floating_point() and not name.startswith(("frustum", "bev_")):
                p.copy_(p.half().float())
    model.eval()
    with torch.no_grad():
        x = pack_sequence_dim(image[:, :s])
        ip, ep = pack_sequence_dim(intrinsics[:, :s]), pack_sequence_dim(extrinsics[:, :s])
        geometry = model.get_geometry(ip, ep)
        enc = model.encoder_forward(x)
        bev = unpack_sequence_dim(model.projection_to_birds_eye_view(enc, geometry), b, s)
        warped = cumulative_warp_features(bev.clone(), egomotion[:, :s], mode="bilinear",
                                          spatial_extent=model.spatial_extent)
        out = model(image, intrinsics, extrinsics, egomotion)
        instance = predict_instance_segmentation(out, spatial_extent=model.spatial_extent)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    meta = {"config": json.dumps(cfg_dict), "case": os.path.basename(a.out), "seed": str(a.seed),
            "source": "upstream PowerBEV via tools/make_golden.py"}
    case = {"image": image, "intrinsics": intrinsics, "extrinsics": extrinsics, "future_egomotion": egomotion,
            "geometry": geometry, "encoder_features": enc, "bev_features": bev, "bev_warped": warped,
            "segmentation": out["segmentation"], "instance_flow": out["instance_flow"], "instance": instance}
    save_file({k: v.contiguous() for k, v in case.items()}, a.out + ".case.safetensors", metadata=meta)
    sd = {"model." + k: (v.half() if v.is_floating_point() and not k.startswith(("frustum", "bev_")) else v).contiguous()
          for k, v in model.state_dict().items()}
    save_file(sd, a.out + ".weights.safetensors", metadata=meta)
    fg = (out["segmentation"].argmax(2) == 1).float().mean().item()
    print(f"wrote {a.out}.case/.weights.safetensors; foreground {fg:.3f}, "
          f"instances at t=0: {int(instance[:, 1].max())}")


if __name__ == "__main__":
    main()
