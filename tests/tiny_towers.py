"""Tiny random towers built with transformers' real architecture code, for tests that need whole models.

`hf_towers(root)` builds a `Dinov2WithRegistersModel` and a `CLIPModel`, nudges their weights away from the
init (so heads, patches and synonyms differ), and saves both with `save_pretrained`: the layout a user
downloads from the Hub, which the package's converters read. Same arguments, same weights.
"""

from __future__ import annotations

from pathlib import Path


def hf_towers(
    root: Path,
    *,
    width: int = 32,
    image_size: int = 56,
    dino_layers: int = 2,
    clip_text_layers: int = 1,
    clip_vision_layers: int = 1,
    clip_patch: int = 16,
    projection_dim: int = 16,
    perturb: float = 0.05,
    names: tuple[str, str] = ("hf_dino", "hf_clip"),
    seed: int = 0,
):
    """Save tiny random DINOv2-with-registers (4 heads, 4 registers, patch 14) and CLIP models under
    `root / names[0]` and `root / names[1]`; returns the two PyTorch models (eval mode)."""
    import torch
    from transformers import CLIPConfig, CLIPModel, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    torch.manual_seed(seed)
    dino = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(
        hidden_size=width, num_hidden_layers=dino_layers, num_attention_heads=4, intermediate_size=2 * width,
        image_size=image_size, patch_size=14, num_register_tokens=4)).eval()
    clip = CLIPModel(CLIPConfig(
        text_config=dict(hidden_size=width, intermediate_size=2 * width, num_hidden_layers=clip_text_layers,
                         num_attention_heads=2),
        vision_config=dict(hidden_size=width, intermediate_size=2 * width,
                           num_hidden_layers=clip_vision_layers, num_attention_heads=2, image_size=32,
                           patch_size=clip_patch),
        projection_dim=projection_dim)).eval()
    if perturb:
        with torch.no_grad():
            for model in (dino, clip):
                for param in model.parameters():
                    param.add_(perturb * torch.randn_like(param))
    dino.save_pretrained(Path(root) / names[0])
    clip.save_pretrained(Path(root) / names[1])
    return dino, clip


def save_random_clip(path) -> str:
    """A tiny random CLIP checkpoint (text and vision towers of width 32) saved at `path`; its path as str."""
    from sedino_jax.checkpoint import save_checkpoint
    from sedino_jax.towers.clip import ClipConfig, ClipTextConfig, ClipVisionConfig, init_params

    config = ClipConfig(
        text=ClipTextConfig(width=32, mlp_dim=64, depth=1, num_heads=2),
        vision=ClipVisionConfig(image_size=32, patch_size=16, width=32, mlp_dim=64, depth=1, num_heads=2),
        projection_dim=16,
    )
    save_checkpoint(path, init_params(config, 0), {**config.to_dict(), "source": "random"})
    return str(path)
