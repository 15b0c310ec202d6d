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

With the junction table that `cathnav sim anatomies --from 0 --count 50`
writes (junctions.csv) as a second argument, it also probes what a policy
must see to start a turn in an anatomy it has not seen: how far ahead the
next bifurcation of the episode's route lies (mm of insertion, clipped to
60), from the tokens, from the insertion depth alone (what the axis
positions tell) and from both, 30 training anatomies to the held-out ten,
with the ridge and with a small MLP; and, as the cases where it can be
read, within the training anatomies and within anatomy 0.

    .venv/bin/python scripts/token-probe.py CACHE_DIR junctions.csv
"""
import sys

import torch

from feature_cache import open_cache

cache = sys.argv[1] if len(sys.argv) > 1 else sys.exit(__doc__)
ix, tok = open_cache(cache)
p, d = ix["tokens"], ix["dim"]
demos = [e for e in ix["episodes"] if e.get("labels") is None]


step_of_cache = max(1, ix.get("frame_step", 1))
grid = int(round((p - 1) ** 0.5))


def ticks(e, step):
    """The ticks to sample: every `step`th; in a sparse cache (`cathnav cache
    --frame-step N`) the ticks where a frame was encoded, every step / N'th."""
    ft = e["frame_of_tick"]
    if step_of_cache == 1:
        return range(0, len(ft), step)
    fresh = [t for t in range(len(ft)) if t == 0 or ft[t] != ft[t - 1]]
    return fresh[:: max(1, step // step_of_cache)]


def features(i):
    """One frame's tokens as a vector; a large patch grid (the paper
    preset's 16 by 16) averaged to 4 by 4 beside the CLS token, so the ridge
    stays small."""
    x = tok[i].float()
    if grid * grid + 1 == p and grid > 8:
        patches = x[1:].T.reshape(d, grid, grid)
        pooled = torch.nn.functional.adaptive_avg_pool2d(patches, 4).reshape(d, 16).T
        x = torch.cat([x[:1], pooled])
    return x.reshape(-1)


def sampled(episodes, step):
    """(episode, tick, that tick's frame features) for each sampled tick."""
    for e in episodes:
        for t in ticks(e, step):
            yield e, t, features(e["first_frame"] + e["frame_of_tick"][t])


def sample(episodes, step, less_first):
    xs, ys = [], []
    for e, t, x in sampled(episodes, step):
        xs.append(x - features(e["first_frame"]) if less_first else x)
        ys.append(torch.tensor(e["positions"][t]))
    return torch.stack(xs), torch.stack(ys)


def zscored(x, xt):
    """Both by the fitted frames' statistics, each spread floored at a
    quarter of the mean (as the head's frame statistics are)."""
    std = x.std(0)
    m, s = x.mean(0), std.clamp_min(std.mean() * 0.25)
    return (x - m) / s, (xt - m) / s


def r2_of(pred, yt):
    return [round(v, 3) for v in (1 - ((pred - yt) ** 2).sum(0) / ((yt - yt.mean(0)) ** 2).sum(0)).tolist()]


def r2(fit, test, strength):
    (x, y), (xt, yt) = fit, test
    x, xt = zscored(x, xt)
    ym = y.mean(0)
    w = torch.linalg.solve(x.T @ x + strength * x.shape[0] * torch.eye(x.shape[1]) / 100, x.T @ (y - ym))
    return r2_of(xt @ w + ym, yt)


a0 = [e for e in demos if e.get("anatomy") == 0]
fit0 = [e for e in a0 if e["episode_id"].endswith("ep000")]
test0 = [e for e in a0 if e["episode_id"].endswith("ep001")]
train = [e for e in demos if (e.get("anatomy") or 0) < 30]
held_out = [e for e in demos if 40 <= (e.get("anatomy") or 0) < 50]
print(f"{cache}: {p} tokens of {d}, a frame every {step_of_cache} ticks")
print("R2 of (depth, rotation, knob)")
for less_first in (False, True):
    name = "frame less the episode's first frame" if less_first else "frame tokens"
    if fit0 and test0:
        print(f"{name}, within anatomy 0: {r2(sample(fit0, 2, less_first), sample(test0, 2, less_first), 10.0)}")
    for strength in (10.0, 100.0, 1000.0):
        print(f"{name}, 30 training anatomies to held-out 40..49, ridge {strength:g}: {r2(sample(train, 24, less_first), sample(held_out, 12, less_first), strength)}")


if len(sys.argv) > 2:
    import csv

    ahead_of = {}
    for r in csv.DictReader(open(sys.argv[2])):
        ahead_of.setdefault((int(r["anatomy"]), r["target"]), []).append(float(r["depth_mm"]))
    CLIP = 60.0

    def ahead(e, depth):
        js = [j - depth for j in ahead_of.get((e.get("anatomy") or 0, e["scenario"]), []) if j > depth]
        return min(min(js), CLIP) if js else CLIP

    def junction_sample(episodes, step):
        xs, ds, ys = [], [], []
        for e, t, x in sampled(episodes, step):
            depth = e["positions"][t][0]
            xs.append(x)
            ds.append(torch.tensor([depth, depth * depth / 100.0]))
            ys.append(torch.tensor([ahead(e, depth)]))
        return torch.stack(xs), torch.stack(ds), torch.stack(ys)

    missing = {(e.get("anatomy") or 0) for e in train + held_out} - {a for a, _ in ahead_of}
    if missing:
        sys.exit(f"{sys.argv[2]} lacks anatomies {sorted(missing)}: write it with cathnav sim anatomies --from 0 --count 50")
    xf, df, yf = junction_sample(train, 24)
    xt, dt, yt = junction_sample(held_out, 12)
    print(f"R2 of the distance to the route's next bifurcation (clipped to {CLIP:g} mm), 30 training anatomies to held-out 40..49")
    print(f"insertion depth alone (and its square): {r2((df, yf), (dt, yt), 0.01)}")
    for strength in (10.0, 100.0, 1000.0):
        print(f"frame tokens, ridge {strength:g}: {r2((xf, yf), (xt, yt), strength)}")
        both = (torch.cat([xf, df], 1), yf), (torch.cat([xt, dt], 1), yt)
        print(f"frame tokens and depth, ridge {strength:g}: {r2(*both, strength)}")

    def mlp_r2(fit, test, steps=1500, seed=0):
        """A small MLP probe (one hidden layer of 256, Adam, weight decay),
        for what a linear read misses: the same fit and test frames."""
        (x, y), (xt, yt) = fit, test
        x, xt = zscored(x, xt)
        ym, ys = y.mean(0), y.std(0)
        torch.manual_seed(seed)
        net = torch.nn.Sequential(torch.nn.Dropout(0.2), torch.nn.Linear(x.shape[1], 256), torch.nn.GELU(), torch.nn.Linear(256, y.shape[1]))
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.05)
        g = torch.Generator().manual_seed(seed)
        for _ in range(steps):
            i = torch.randint(0, x.shape[0], (256,), generator=g)
            loss = ((net(x[i]) - (y[i] - ym) / ys) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            return r2_of(net(xt) * ys + ym, yt)

    print(f"MLP probe, frame tokens: {mlp_r2((xf, yf), (xt, yt))}")
    print(f"MLP probe, frame tokens and depth: {mlp_r2((torch.cat([xf, df], 1), yf), (torch.cat([xt, dt], 1), yt))}")
    # The same MLP fitted and tested within the training anatomies (every
    # other episode), so a weak figure across anatomies is not the probe's.
    half = train[::2], train[1::2]
    (xa, da, ya), (xb, db, yb) = junction_sample(half[0], 24), junction_sample(half[1], 24)
    print(f"MLP probe, frame tokens, training anatomies to their other demonstrations: {mlp_r2((xa, ya), (xb, yb))}")
    # Where the way ahead is known to be in the frames: within anatomy 0,
    # where each target's bifurcations lie at the same depths in every
    # episode, from each target's first demonstration to its second.
    if fit0 and test0:
        (x0, d0, y0), (x1, d1, y1) = junction_sample(fit0, 2), junction_sample(test0, 2)
        print(f"within anatomy 0: ridge 10 {r2((x0, y0), (x1, y1), 10.0)}, MLP {mlp_r2((x0, y0), (x1, y1))}")
