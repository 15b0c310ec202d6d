#!/usr/bin/env python3
"""What a linear probe reads from the frame tokens within one anatomy and
across anatomies (manual/results.md, release 14). Reads a feature cache
that `cathnav train --cache` built for a dataset of several anatomies (the
demonstrations of scripts/anatomies.sh):

    .venv/bin/python scripts/token-probe.py CACHE_DIR

A ridge regression from every token of a frame (each feature z-scored over
the training frames, its spread floored at a quarter of the mean as the
head's frame statistics are) to the rig's axis positions (depth, rotation,
knob angle), tested on frames it was not fitted on: within anatomy 0 (fit
on each target's first demonstration, test on its second) and from the 30
training anatomies to the held-out 40..49; the frame tokens themselves,
and the same less the episode's first frame (the catheter at the entry).
"""
import json
import sys

import torch

cache = sys.argv[1] if len(sys.argv) > 1 else sys.exit(__doc__)
ix = json.load(open(f"{cache}/index.json"))
p, d = ix["tokens"], ix["dim"]
last = ix["episodes"][-1]
frames = last["first_frame"] + last["frames"]
tok = torch.from_file(f"{cache}/tokens.f16", shared=False, size=frames * p * d, dtype=torch.float16).view(frames, p, d)
demos = [e for e in ix["episodes"] if e.get("labels") is None]


def sample(episodes, step, less_first):
    xs, ys = [], []
    for e in episodes:
        f0 = e["first_frame"]
        for t in range(0, e["frames"], step):
            x = tok[f0 + e["frame_of_tick"][t]].float()
            if less_first:
                x = x - tok[f0].float()
            xs.append(x.reshape(-1))
            ys.append(torch.tensor(e["positions"][t]))
    return torch.stack(xs), torch.stack(ys)


def r2(fit, test, strength):
    (x, y), (xt, yt) = fit, test
    std = x.std(0)
    m, s = x.mean(0), std.clamp_min(std.mean() * 0.25)
    x, xt = (x - m) / s, (xt - m) / s
    ym = y.mean(0)
    w = torch.linalg.solve(x.T @ x + strength * x.shape[0] * torch.eye(x.shape[1]) / 100, x.T @ (y - ym))
    pred = xt @ w + ym
    return [round(v, 3) for v in (1 - ((pred - yt) ** 2).sum(0) / ((yt - yt.mean(0)) ** 2).sum(0)).tolist()]


a0 = [e for e in demos if e.get("anatomy") == 0]
fit0 = [e for e in a0 if e["episode_id"].endswith("ep000")]
test0 = [e for e in a0 if e["episode_id"].endswith("ep001")]
train = [e for e in demos if (e.get("anatomy") or 0) < 30]
held_out = [e for e in demos if 40 <= (e.get("anatomy") or 0) < 50]
print("R2 of (depth, rotation, knob)")
for less_first in (False, True):
    name = "frame less the episode's first frame" if less_first else "frame tokens"
    print(f"{name}, within anatomy 0: {r2(sample(fit0, 2, less_first), sample(test0, 2, less_first), 10.0)}")
    for strength in (10.0, 100.0, 1000.0):
        print(f"{name}, 30 training anatomies to held-out 40..49, ridge {strength:g}: {r2(sample(train, 24, less_first), sample(held_out, 12, less_first), strength)}")
