"""Opens a feature cache that `cathnav train --cache` or `cathnav cache`
built: its index (index.json) and its tokens (tokens.f16) as a float16
tensor [frames, tokens, dim]. Shared by the probe scripts beside it."""
import json

import torch


def open_cache(cache):
    ix = json.load(open(f"{cache}/index.json"))
    p, d = ix["tokens"], ix["dim"]
    last = ix["episodes"][-1]
    frames = last["first_frame"] + last["frames"]
    tok = torch.from_file(f"{cache}/tokens.f16", shared=False, size=frames * p * d, dtype=torch.float16).view(frames, p, d)
    return ix, tok
