#!/usr/bin/env python3
"""PyTorch reference for cathnav's DINO-CVA (encoder and head).

Builds small, seeded PyTorch equivalents of the DINOv2 encoder (official
`facebookresearch/dinov2` module layout) and of the DINO-CVA head (DESIGN.md
section 5), and writes safetensors fixtures under tests/fixtures/ that the Rust
tests load: weights in official AND Hugging Face names, inputs, and outputs.

Run (torch 2.x):  python scripts/reference/dino_cva_reference.py
It also prints the paper configuration's parameter counts.

Round trip: `DinoCvaHead(...).load_state_dict(safetensors.torch.load_file(
"CHECKPOINT/policy.safetensors"))` loads a cathnav head; `save_file(model.
state_dict(), ...)` writes one cathnav loads.
"""
import math
import os
import sys

import torch
import torch.nn as nn
import torch.nn.functional as F

try:
    from safetensors.torch import save_file
except ImportError:  # the venv may lack it: write the format by hand
    save_file = None

import json
import struct

OUT = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures")


def write_safetensors(tensors, path):
    """Minimal safetensors writer (uint8 stays U8, anything else F32), so the
    script needs only torch."""
    if save_file is not None:
        save_file({k: v.contiguous() for k, v in tensors.items()}, path)
        return
    header, blobs, off = {}, [], 0
    for k in sorted(tensors):
        u8 = tensors[k].dtype == torch.uint8
        t = tensors[k].detach().contiguous() if u8 else tensors[k].detach().to(torch.float32).contiguous()
        flat = t.flatten().tolist()
        b = struct.pack(f"<{len(flat)}{'B' if u8 else 'f'}", *flat)  # no numpy needed
        header[k] = {"dtype": "U8" if u8 else "F32", "shape": list(t.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


# ---------------------------------------------------------------- encoder
class Attention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x):
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * (C // self.heads) ** -0.5, qkv[1], qkv[2]
        a = (q @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((a @ v).transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))  # exact erf GELU


class LayerScale(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, dim, heads, hidden):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, hidden)
        self.ls2 = LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, patch, dim):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)


class DinoV2(nn.Module):
    """The official dinov2 DinoVisionTransformer's layout and names."""

    def __init__(self, dim, depth, heads, mlp, patch, grid):
        super().__init__()
        self.patch = patch
        self.patch_embed = PatchEmbed(patch, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.blocks = nn.ModuleList([Block(dim, heads, mlp) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate(self, h0, w0, source):
        pos = self.pos_embed.float()
        cls, patch = pos[:, :1], pos[:, 1:]
        M = int(math.sqrt(patch.shape[1]))
        dim = patch.shape[-1]
        grid = patch.reshape(1, M, M, dim).permute(0, 3, 1, 2)
        if source == "official":  # dinov2/models/vision_transformer.py
            s = (w0 + 0.1) / M, (h0 + 0.1) / M
            grid = F.interpolate(grid, mode="bicubic", antialias=False, scale_factor=s)
        else:  # transformers Dinov2Embeddings.interpolate_pos_encoding
            grid = F.interpolate(grid, size=(h0, w0), mode="bicubic", align_corners=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat([cls, grid], dim=1).to(self.pos_embed.dtype)

    def forward(self, x, source="official"):
        B, _, H, W = x.shape
        t = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(B, -1, -1), t], dim=1)
        t = t + self.interpolate(H // self.patch, W // self.patch, source)
        for b in self.blocks:
            t = b(t)
        return self.norm(t)


def hf_names(sd):
    """Official names -> Hugging Face Dinov2Model names (qkv split)."""
    out = {}
    for k, v in sd.items():
        if k == "cls_token":
            out["embeddings.cls_token"] = v
        elif k == "mask_token":
            out["embeddings.mask_token"] = v
        elif k == "pos_embed":
            out["embeddings.position_embeddings"] = v
        elif k.startswith("patch_embed.proj."):
            out["embeddings.patch_embeddings.projection." + k.split(".")[-1]] = v
        elif k.startswith("norm."):
            out["layernorm." + k.split(".")[-1]] = v
        else:
            p = k.split(".")
            i, rest = p[1], ".".join(p[2:])
            pre = f"encoder.layer.{i}."
            if rest.startswith("attn.qkv."):
                kind = p[-1]
                q, kk, vv = v.chunk(3, dim=0)
                out[pre + f"attention.attention.query.{kind}"] = q
                out[pre + f"attention.attention.key.{kind}"] = kk
                out[pre + f"attention.attention.value.{kind}"] = vv
            elif rest.startswith("attn.proj."):
                out[pre + "attention.output.dense." + p[-1]] = v
            elif rest == "ls1.gamma":
                out[pre + "layer_scale1.lambda1"] = v
            elif rest == "ls2.gamma":
                out[pre + "layer_scale2.lambda1"] = v
            else:  # norm1, norm2, mlp.fc1, mlp.fc2 keep their names
                out[pre + rest] = v
    return out


# ---------------------------------------------------------------- head
class DinoCvaHead(nn.Module):
    """DESIGN.md section 5. Inputs: frame tokens [B,N,P,d], z-scored states
    [B,N,3], goal CLS [B,d]. Output: the next state [B,3] (raw units)."""

    def __init__(self, d=384, n=50, heads=8, layers=4, t_heads=8, ffn=1024, mlp=(512, 256, 128)):
        super().__init__()
        self.n = n
        self.state_proj = nn.Linear(3, d)
        self.pos_f = nn.Parameter(torch.zeros(n, d))
        self.pos_s = nn.Parameter(torch.zeros(n, d))
        self.ln_f = nn.LayerNorm(d)
        self.ln_s = nn.LayerNorm(d)
        self.xattn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.ln_x = nn.LayerNorm(d)
        layer = nn.TransformerEncoderLayer(d, t_heads, ffn, dropout=0.1, activation="gelu",
                                           batch_first=True, norm_first=False)
        self.temporal = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.ln_h = nn.LayerNorm(d)
        self.gate = nn.Linear(2 * d, d)
        dims = [d, *mlp]
        mods = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.ReLU()]
        mods.append(nn.Linear(dims[-1], 3))
        self.head = nn.Sequential(*mods)

    def fused(self, frames, states):
        B, N, P, d = frames.shape
        q = self.ln_s(self.state_proj(states) + self.pos_s[:N])
        kv = self.ln_f(frames + self.pos_f[:N, None, :]).reshape(B, N * P, d)
        frame_of_key = torch.arange(N * P) // P
        mask = frame_of_key[None, :] > torch.arange(N)[:, None]  # True = hidden
        a, _ = self.xattn(q, kv, kv, attn_mask=mask, need_weights=False)
        return self.ln_x(a)

    def forward(self, frames, states, goal):
        h = self.fused(frames, states)
        N = h.shape[1]
        causal = torch.triu(torch.ones(N, N, dtype=torch.bool), diagonal=1)
        h = self.ln_h(self.temporal(h, mask=causal))
        g = goal[:, None, :].expand_as(h)
        G = torch.sigmoid(self.gate(torch.cat([h, g], dim=-1)))
        z = G * h + (1 - G) * g
        return self.head(z[:, -1])


def randomise(module, scale=0.3):
    """Non-default values everywhere (LayerNorm weights too), so a wrong name
    or a missed step cannot pass by accident."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("norm1.weight") or name.endswith("norm2.weight") or "ln_" in name or name.startswith("norm.") or name.endswith("gamma"):
                p.copy_(1.0 + 0.2 * torch.randn_like(p))
            else:
                p.copy_(scale * torch.randn_like(p))


def count(m):
    return sum(p.numel() for p in m.parameters())


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(20240613)
    # Tiny encoder: 56x56 input, 14-px patches -> 4x4 grid; checkpoint grid 5x5.
    enc = DinoV2(dim=32, depth=2, heads=2, mlp=128, patch=14, grid=5).eval()
    randomise(enc, 0.2)
    sd = {k: v.detach().clone() for k, v in enc.state_dict().items()}
    write_safetensors(sd, os.path.join(OUT, "encoder_official.safetensors"))
    write_safetensors(hf_names(sd), os.path.join(OUT, "encoder_hf.safetensors"))
    x = torch.randn(2, 3, 56, 56)
    with torch.no_grad():
        tok_off = enc(x, "official")
        tok_hf = enc(x, "hf")
        # Interpolation at the paper's grid (37x37 -> 16x16), 8 channels.
        pos = torch.randn(1, 37 * 37 + 1, 8)
        enc8 = DinoV2(dim=8, depth=0, heads=1, mlp=8, patch=14, grid=37)
        enc8.pos_embed.copy_(pos)
        pos_off = enc8.interpolate(16, 16, "official")
        pos_hf = enc8.interpolate(16, 16, "hf")
    write_safetensors({"images": x, "tokens_official": tok_off, "tokens_hf": tok_hf,
                       "pos37": pos, "pos16_official": pos_off, "pos16_hf": pos_hf},
                      os.path.join(OUT, "encoder_io.safetensors"))

    # Small head: d 32, window 6, 5 tokens per frame.
    head = DinoCvaHead(d=32, n=6, heads=4, layers=2, t_heads=4, ffn=64, mlp=(48, 24, 16)).eval()
    randomise(head, 0.3)
    write_safetensors({k: v.detach().clone() for k, v in head.state_dict().items()},
                      os.path.join(OUT, "head_small.safetensors"))
    frames = torch.randn(2, 6, 5, 32)
    states = torch.randn(2, 6, 3)
    goal = torch.randn(2, 32)
    with torch.no_grad():
        fused = head.fused(frames, states)
        pred = head(frames, states, goal)
    write_safetensors({"frames": frames, "states": states, "goal": goal, "fused": fused, "pred": pred},
                      os.path.join(OUT, "head_io.safetensors"))

    paper = DinoCvaHead()
    vits = DinoV2(dim=384, depth=12, heads=6, mlp=1536, patch=14, grid=37)
    print(f"paper head parameters: {count(paper):,}")
    print(f"DINOv2 ViT-S/14 parameters: {count(vits):,}")
    for k in list(head.state_dict())[:8]:
        print("head key:", k)


if __name__ == "__main__":
    sys.exit(main())
