#!/usr/bin/env python3
"""PyTorch baseline for `cathnav bench policy`: the same modules at paper size,
timed the same way (p50/p99 over STEPS after one warm-up), so the two can be
run side by side on the same machine.

    python scripts/reference/bench_reference.py [STEPS] [THREADS]
"""
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from dino_cva_reference import DinoCvaHead, DinoV2  # noqa: E402


def measure(name, prec, steps, f):
    f()
    ts = []
    for _ in range(steps):
        t = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    q = lambda p: ts[round((len(ts) - 1) * p)]
    print(f"{name:<48} {prec:>6} {len(ts):>6} {q(0.5):>10.2f} {q(0.99):>10.2f}", flush=True)


def main():
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    if len(sys.argv) > 2:
        torch.set_num_threads(int(sys.argv[2]))
    print(f"pytorch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'measurement':<48} {'prec':>6} {'steps':>6} {'p50 ms':>10} {'p99 ms':>10}")
    enc = DinoV2(384, 12, 6, 1536, 14, 37).eval()
    head = DinoCvaHead().eval()
    x = torch.randn(1, 3, 224, 224)
    tokens = torch.randn(1, 50, 257, 384)
    states = torch.randn(1, 50, 3)
    goal = torch.randn(1, 384)
    with torch.no_grad():
        for prec, dt in (("f32", torch.float32), ("bf16", torch.bfloat16)):
            e, h = enc.to(dt), head.to(dt)
            measure("encoder, one frame", prec, steps, lambda: e(x.to(dt)))
            measure("head, plain form", prec, steps, lambda: h(tokens.to(dt), states.to(dt), goal.to(dt)))


if __name__ == "__main__":
    main()
