"""The facebookresearch DINOv2 ViT in PyTorch, as a reference for `.pth` checkpoints (verify and tests).

Written here from the structure of `facebookresearch/dinov2`'s `DinoVisionTransformer` (no code copied): it
loads the original state-dict names strictly and interpolates position embeddings with the original call
(`scale_factor=(n + 0.1) / M` for non-register models, `antialias=True, size=n` for register models), which
the Hugging Face classes do not reproduce. Only what inference needs: no masking, no drop-path, no chunks.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.scale = heads, (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)  # output rows q | k | v
        self.proj = nn.Linear(dim, dim)
        self.last_logits: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * self.scale, qkv[1], qkv[2]
        logits = q @ k.transpose(-2, -1)  # (B, H, N, N)
        self.last_logits = logits
        return self.proj((logits.softmax(dim=-1) @ v).transpose(1, 2).reshape(b, n, c))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.w12, self.w3 = nn.Linear(dim, 2 * hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(gate) * up)


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_dim: int, swiglu: bool):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim, eps=1e-6), nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.mlp = _SwiGLU(dim, mlp_dim) if swiglu else _Mlp(dim, mlp_dim)
        self.ls1, self.ls2 = _LayerScale(dim), _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, patch: int, channels: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(channels, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class FacebookDinoVisionTransformer(nn.Module):
    """Inference-only DinoVisionTransformer: `forward(images NCHW)` -> normalised tokens and last logits."""

    def __init__(
        self,
        *,
        dim: int,
        depth: int,
        heads: int,
        mlp_dim: int,
        swiglu: bool = False,
        patch: int = 14,
        channels: int = 3,
        pos_grid: int = 37,
        registers: int = 0,
    ):
        super().__init__()
        self.patch, self.registers = patch, registers
        # the released models: offset 0.1 without registers; antialias and offset 0 with them
        self.interpolate_offset = 0.0 if registers else 0.1
        self.interpolate_antialias = bool(registers)
        self.patch_embed = _PatchEmbed(patch, channels, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, registers, dim)) if registers else None
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.blocks = nn.ModuleList([_Block(dim, heads, mlp_dim, swiglu) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, x: torch.Tensor, height: int, width: int) -> torch.Tensor:
        num_patches, num_positions = x.shape[1] - 1, self.pos_embed.shape[1] - 1
        if num_patches == num_positions and height == width:
            return self.pos_embed
        pos = self.pos_embed.float()
        m = int(math.sqrt(num_positions))
        gh, gw = height // self.patch, width // self.patch
        if self.interpolate_offset:
            kwargs = {
                "scale_factor": ((gh + self.interpolate_offset) / m, (gw + self.interpolate_offset) / m)
            }
        else:
            kwargs = {"size": (gh, gw)}
        grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, mode="bicubic", antialias=self.interpolate_antialias, **kwargs)
        assert grid.shape[-2:] == (gh, gw)
        grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat((pos[:, :1], grid), dim=1).to(x.dtype)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        _, _, height, width = images.shape
        x = self.patch_embed(images)
        x = torch.cat((self.cls_token.expand(x.shape[0], -1, -1), x), dim=1)
        x = x + self.interpolate_pos_encoding(x, height, width)
        if self.register_tokens is not None:
            x = torch.cat((x[:, :1], self.register_tokens.expand(x.shape[0], -1, -1), x[:, 1:]), dim=1)
        for blk in self.blocks:
            x = blk(x)
        x_norm = self.norm(x)
        r = self.registers
        return {
            "cls_token": x_norm[:, 0],
            "register_tokens": x_norm[:, 1 : 1 + r],
            "patch_tokens": x_norm[:, 1 + r :].reshape(
                x.shape[0], height // self.patch, width // self.patch, -1
            ),
            "attn_logits": self.blocks[-1].attn.last_logits,
        }
