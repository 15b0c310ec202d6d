#!/usr/bin/env python3
"""How well a goal image's CLS tokens say which target it shows, across
anatomies (manual/results.md, release 14). Reads a feature cache that
`cathnav cache` built for a dataset of several anatomies:

    .venv/bin/python scripts/goal-separability.py CACHE_DIR

For each (anatomy, target) goal (the last frame of its first
demonstration) it prints the mean distance between goals of other targets
in the same anatomy, between goals of the same target in other anatomies,
and how often the nearest goal of another anatomy shows the same target
(chance: 1 in 9); for the CLS tokens alone and for the CLS tokens less
the episode's first frame (what --goal-relative reads, at the entry).
"""
import sys

import torch

from feature_cache import open_cache

cache = sys.argv[1] if len(sys.argv) > 1 else sys.exit(__doc__)
ix, tok = open_cache(cache)
p, d = ix["tokens"], ix["dim"]
goals, firsts = {}, {}
for e in ix["episodes"]:
    key = (e.get("anatomy"), e["scenario"])
    if e.get("labels") is None and key not in goals:
        goals[key] = e["first_frame"] + e["frames"] - 1
        firsts[key] = e["first_frame"]
keys = sorted(goals, key=lambda k: (k[0] or 0, str(k[1])))
anat = torch.tensor([k[0] or 0 for k in keys])
target = torch.tensor([int(str(k[1]).lstrip("P")) for k in keys])
same_anatomy = (anat[:, None] == anat[None]) & (target[:, None] != target[None])
same_target = (target[:, None] == target[None]) & (anat[:, None] != anat[None])
cls = torch.stack([tok[goals[k], 0].float() for k in keys])
rel = torch.stack([tok[goals[k], 0].float() - tok[firsts[k], 0].float() for k in keys])
print(f"{len(keys)} goals in {len(set(anat.tolist()))} anatomies")
for name, x in [("goal CLS", cls), ("goal CLS less the entry frame's", rel)]:
    dist = torch.cdist(x, x)
    other = dist.clone()
    other[anat[:, None] == anat[None]] = float("inf")
    hit = (target[other.argmin(1)] == target).float().mean().item()
    print(f"{name}: other targets, same anatomy {dist[same_anatomy].mean():.3f}; "
          f"same target, other anatomies {dist[same_target].mean():.3f}; "
          f"nearest goal of another anatomy shows the same target {100 * hit:.0f} % (chance 11 %)")
