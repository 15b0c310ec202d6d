#!/usr/bin/env python3
"""Converts a PyTorch checkpoint (e.g. the official dinov2_vits14_pretrain.pth)
to safetensors, which cathnav reads. Needs only torch.

    python scripts/reference/pth_to_safetensors.py dinov2_vits14_pretrain.pth dinov2_vits14.safetensors
"""
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
from dino_cva_reference import write_safetensors  # noqa: E402


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sd = torch.load(sys.argv[1], map_location="cpu", weights_only=True)
    for key in ("model", "state_dict", "teacher"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    sd = {k: v.float() for k, v in sd.items() if torch.is_tensor(v)}
    write_safetensors(sd, sys.argv[2])
    print(f"wrote {len(sd)} tensors to {sys.argv[2]}")


if __name__ == "__main__":
    main()
