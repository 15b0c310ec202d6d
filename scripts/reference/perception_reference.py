#!/usr/bin/env python3
"""PyTorch reference for cathnav's trained perception (issue 41).

The CNN of `src/learn/perception.rs` in PyTorch, with the same weight names
(module path = weight name: c1.weight ... fc2.bias), so a perception that
`cathnav train-perception` wrote loads here and one trained here loads in
cathnav:

    net = Perception(**toml["config"])           # size, channels, grid, hidden
    net.load_state_dict(safetensors.torch.load_file("p3/perception.safetensors"))
    tokens = net.tokens(frames_and_goals_uint8, dim=20)   # [B, 1 + g*g, dim]

Run (torch 2.x):  python scripts/reference/perception_reference.py
It writes tests/fixtures/perception_small.safetensors (seeded weights of a
small configuration) and perception_io.safetensors (an input batch, the raw
features and patch channels, and the tokens as a head reads them); the Rust
test `perception::tests::matches_the_pytorch_reference` checks cathnav gives
the same to 1e-4. With a folder argument it checks that perception instead:

    python scripts/reference/perception_reference.py p3   # cathnav's own tokens are compared by the Rust test
"""
import json
import os
import struct
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

# The layout of the ground truth's tokens (src/sim/truth.rs).
FEATURES = 16
PATCH_CHANNELS = 4
MIN_DIM = FEATURES + PATCH_CHANNELS

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures")


class Perception(nn.Module):
    """Five 3x3 convolutions (strides 2, 2, 1, 2, 1) over the frame and the
    goal stacked channel on channel, a 1x1 patch head pooled to the grid,
    and a two-layer feature head over the last map."""

    def __init__(self, size=64, channels=32, grid=8, hidden=256):
        super().__init__()
        a, b, c = channels, channels * 2, channels * 3
        m = size // 8
        self.grid = grid
        self.c1 = nn.Conv2d(6, a, 3, stride=2, padding=1)
        self.c2 = nn.Conv2d(a, b, 3, stride=2, padding=1)
        self.c3 = nn.Conv2d(b, b, 3, stride=1, padding=1)
        self.c4 = nn.Conv2d(b, c, 3, stride=2, padding=1)
        self.c5 = nn.Conv2d(c, c, 3, stride=1, padding=1)
        self.patch = nn.Conv2d(c, PATCH_CHANNELS, 1)
        self.fc1 = nn.Linear(c * m * m, hidden)
        self.fc2 = nn.Linear(hidden, FEATURES)

    def forward(self, x):
        """x [B, 6, S, S] in 0..1: features [B, 16], patches [B, 4, g, g]."""
        h = x - 0.5
        for conv in (self.c1, self.c2, self.c3, self.c4, self.c5):
            h = F.relu(conv(h))
        p = F.adaptive_avg_pool2d(self.patch(h), (self.grid, self.grid))
        f = self.fc2(F.relu(self.fc1(h.flatten(1))))
        return f, p

    @staticmethod
    def as_truth_takes(f):
        """Each feature in its range, the yes-or-no ones decided (on the
        route: -1 or 1, 0 read as 1; past the last bifurcation: 0 or 1)."""
        f = f.clamp(-1.0, 1.0)
        on_route = torch.sign(f[:, 4:5])
        on_route = torch.where(on_route != 0, on_route, torch.ones_like(on_route))
        past_last = (f[:, 6:7] > 0.5).float()
        to_target = f[:, 15:16].clamp(0.0, 1.0)
        return torch.cat([f[:, 0:4], on_route, f[:, 5:6], past_last, f[:, 7:15], to_target], 1)

    @torch.no_grad()
    def tokens(self, x_u8, dim=MIN_DIM):
        """x_u8 [B, 6, S, S] uint8: tokens [B, 1 + g*g, dim] as a head reads them."""
        f, p = self.forward(x_u8.float() / 255.0)
        f = self.as_truth_takes(f)
        heat = p[:, 0:3].clamp(0.0, 1.0)
        heat = torch.where(heat >= 0.05, heat, torch.zeros_like(heat))
        lumen = p[:, 3:4].clamp(-1.0, 1.0)
        lumen = torch.where(lumen > -0.9, lumen, torch.full_like(lumen, -1.0))
        p = torch.cat([heat, lumen], 1)
        b, g = f.shape[0], self.grid
        feats = f.unsqueeze(1).expand(b, 1 + g * g, FEATURES)
        patches = torch.cat([torch.zeros(b, PATCH_CHANNELS, 1), p.flatten(2)], 2).transpose(1, 2)
        pad = torch.zeros(b, 1 + g * g, dim - MIN_DIM)
        return torch.cat([feats, patches, pad], 2)


# The safetensors format by hand (the project's venv has torch, not the
# safetensors package): the writer is the paper model's reference's; the
# reader, an 8-byte header length, a JSON header, the data.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dino_cva_reference import write_safetensors as save_file  # noqa: E402

DTYPES = {"F32": torch.float32, "U8": torch.uint8}


def load_file(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        dtype = DTYPES[v["dtype"]]
        a, b = v["data_offsets"]
        raw = bytearray(data[8 + n + a : 8 + n + b])
        out[k] = torch.frombuffer(raw, dtype=torch.uint8).view(dtype).reshape(v["shape"]).clone()
    return out


def main():
    if len(sys.argv) > 1:
        import tomllib

        folder = sys.argv[1]
        with open(os.path.join(folder, "perception.toml"), "rb") as f:
            cfg = tomllib.load(f)["config"]
        net = Perception(**cfg)
        net.load_state_dict(load_file(os.path.join(folder, "perception.safetensors")))
        n = sum(p.numel() for p in net.parameters())
        print(f"{folder}: {cfg}, {n:,} weights, loads with cathnav's names")
        return
    torch.manual_seed(41)
    cfg = dict(size=32, channels=4, grid=4, hidden=16)
    net = Perception(**cfg)
    # Weights large enough that every layer matters, and biases that move
    # the heats and lumen across the snaps of `tokens`.
    with torch.no_grad():
        for p in net.parameters():
            p.uniform_(-0.4, 0.4)
    x = torch.randint(0, 256, (3, 6, cfg["size"], cfg["size"]), dtype=torch.uint8)
    f, p = net(x.float() / 255.0)
    tokens = net.tokens(x, dim=MIN_DIM + 4)
    os.makedirs(OUT, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, os.path.join(OUT, "perception_small.safetensors"))
    save_file({"input": x.contiguous(), "features": f.detach().contiguous(), "patches": p.detach().contiguous(), "tokens": tokens.contiguous()}, os.path.join(OUT, "perception_io.safetensors"))
    print(f"wrote perception_small.safetensors ({cfg}) and perception_io.safetensors: features {tuple(f.shape)}, patches {tuple(p.shape)}, tokens {tuple(tokens.shape)}")


if __name__ == "__main__":
    main()
