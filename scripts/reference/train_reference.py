#!/usr/bin/env python3
"""PyTorch baseline for `cathnav train-bench`: full training steps (forward,
MSE, backward, Adam 9e-5) of the DINO-CVA head on cached tokens, batch 16,
fp32, random windows (each window's 50 frames gathered on its own, as a
DataLoader over cached tokens gives them). Prints windows per second, to be
run side by side with `cathnav train-bench` on the same machine.

    python scripts/reference/train_reference.py [PRESET] [BATCHES] [THREADS]

PRESET: paper (384 wide, 257 tokens, N=50) or demo (64 wide, 65 tokens).
"""
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from dino_cva_reference import DinoCvaHead  # noqa: E402

PRESETS = {
    "paper": dict(d=384, n=50, heads=8, layers=4, t_heads=8, ffn=1024, mlp=(512, 256, 128), tokens=257),
    "demo": dict(d=64, n=50, heads=4, layers=2, t_heads=4, ffn=128, mlp=(128, 64, 32), tokens=65),
}


def main():
    preset = sys.argv[1] if len(sys.argv) > 1 else "paper"
    batches = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    threads = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    torch.set_num_threads(threads)
    torch.manual_seed(1)
    cfg = dict(PRESETS[preset])
    tokens = cfg.pop("tokens")
    head = DinoCvaHead(**cfg).train()
    opt = torch.optim.Adam(head.parameters(), lr=9e-5)
    B, N, d = 16, cfg["n"], cfg["d"]
    # The cache: B*N distinct frames (random windows share none).
    cache = torch.randn(B * N, tokens, d)
    idx = torch.arange(B * N).reshape(B, N)

    def step():
        frames = cache[idx]  # [B, N, P, d]
        states = torch.randn(B, N, 3)
        goal = torch.randn(B, d)
        target = torch.randn(B, 3)
        loss = torch.nn.functional.mse_loss(head(frames, states, goal), target)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t = time.perf_counter()
    for _ in range(batches):
        step()
    wps = batches * B / (time.perf_counter() - t)
    print(f"pytorch {torch.__version__} reference, preset {preset}, batch {B}, {threads} threads, fp32: {wps:.2f} windows/s")


if __name__ == "__main__":
    main()
