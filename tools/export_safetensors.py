#!/usr/bin/env python3
"""Converts a PowerBEV Lightning checkpoint to safetensors with the config embedded.

Usage: tools/export_safetensors.py IN.ckpt OUT.safetensors [--dtype f32|f16|bf16]

The engine reads .ckpt files directly; this is for storing weights as safetensors (smaller, mmap-able,
optionally half precision). Tensor names are kept as the state_dict has them (`model.` prefix
included; the engine strips it). Needs torch and safetensors. The checkpoint is loaded with
weights_only=False because Lightning checkpoints pickle their callbacks: only use it on files you
trust.
"""
import argparse
import json
import pickle
import types

import torch
from safetensors.torch import save_file


class _Tolerant(pickle.Unpickler):
    """Unpickler that stands in a dummy class for globals it cannot import (the Lightning
    callback classes a checkpoint names), so no Lightning install is needed."""

    def find_class(self, module, name):
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (), {"__module__": module, "__setstate__": lambda self, s: None})


_tolerant_pickle = types.ModuleType("tolerant_pickle")
_tolerant_pickle.__dict__.update(pickle.__dict__)
_tolerant_pickle.Unpickler = _Tolerant


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ckpt")
    ap.add_argument("out")
    ap.add_argument("--dtype", default="f32", choices=["f32", "f16", "bf16"])
    a = ap.parse_args()
    ck = torch.load(a.ckpt, map_location="cpu", weights_only=False, pickle_module=_tolerant_pickle)
    sd = ck.get("state_dict", ck)
    dt = {"f32": torch.float32, "f16": torch.float16, "bf16": torch.bfloat16}[a.dtype]
    out = {}
    for k, v in sd.items():
        if not torch.is_tensor(v):
            continue
        v = v.detach().contiguous()
        out[k] = v.to(dt) if v.is_floating_point() else v
    meta = {}
    hp = ck.get("hyper_parameters")
    if hp is not None:
        meta["config"] = json.dumps(hp, default=lambda o: dict(o) if hasattr(o, "items") else str(o))
    save_file(out, a.out, metadata=meta)
    print(f"wrote {len(out)} tensors to {a.out}")


if __name__ == "__main__":
    main()
