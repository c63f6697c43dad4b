"""The Segmenter, and the evaluation under its protocol, end to end against an independent PyTorch
re-statement of the Talk2DINO pipeline.

The reference below is written from the method, not from the package: PIL bicubic resizing and ImageNet
normalisation; mmseg's slide-window rule (a grid of crops, the last flush with the edge, zero-padded when
the image is smaller, summed and divided by the per-pixel window count); transformers' DINOv2 (the same
random weights the package loads) for the final-norm patch tokens and the last block's CLS->patch logits;
φ as plain Linear -> tanh -> Linear from the aligner's weights; per class the max over synonyms of the
cosine; sigmoid, or softmax over classes at temperature 0.01; Talk2DINO's background cleaning;
`F.interpolate(bilinear, align_corners=True)` to the window and to the image; PAMR as Araslanov & Roth's
reference code writes it (shift kernels applied with dilated `conv2d` on replicate-padded images, unbiased
std over the 9 taps of every dilation, softmax over the 8·n neighbours); a constant background channel.
Only the CLIP text features (template-averaged `encode_text`) come from the package's CLIP tower.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from tiny_towers import hf_towers

from eval.datasets import Sample, SegDataset
from eval.segmentation import EvalConfig, build_method, evaluate, scored_classes
from sedino_jax.encoder.segmentation import Segmenter

SIZE = 56  # window side: a 4×4 patch grid
TEMPLATES = ("a photo of a {}.", "a bad photo of the {}.", "an origami {}.")
CLASSES = [["person", "man", "woman"], ["bottle"], ["chair", "seat"]]
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
PAMR_DILATIONS = (1, 2, 4, 8, 12, 24)


# ------------------------------------------------------------------------------------------ the towers
@pytest.fixture(scope="module")
def towers(tmp_path_factory):
    """Tiny random transformers DINOv2-with-registers and CLIP (saved, loaded by the package), φ."""
    from transformers import Dinov2WithRegistersModel

    import sedino_jax
    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.encoder.encoder import SedinoEncoder

    root = tmp_path_factory.mktemp("seg_reference")
    # far from the init: distinct heads, patches and synonyms
    hf_towers(root, image_size=SIZE, perturb=0.3, names=("dino", "clip"))
    aligner = Aligner.random(16, 32, act="tanh", seed=3)
    encoder = SedinoEncoder(sedino_jax.load_dinov2(root / "dino"), sedino_jax.load_clip(root / "clip"),
                            aligner, image_size=SIZE)
    reference_dino = Dinov2WithRegistersModel.from_pretrained(root / "dino", attn_implementation="eager")
    return encoder, reference_dino.eval()


@pytest.fixture(scope="module")
def image(photos):
    """A real photo, small (PAMR's reference runs on the CPU): 90×130 from the VOC picture."""
    return np.ascontiguousarray(photos["voc"][110:200, 160:290])


# ----------------------------------------------------------------------------------------- the reference
def _text_features(encoder, classes) -> list[torch.Tensor]:
    """Per class (S_c, P): per synonym the mean over templates of CLIP's projected text features."""
    out = []
    for names in classes:
        feats = np.asarray(encoder.clip.encode_text([t.format(n) for n in names for t in TEMPLATES]))
        out.append(torch.from_numpy(feats.reshape(len(names), len(TEMPLATES), -1).mean(1)).double())
    return out


def _phi(aligner, text: torch.Tensor) -> torch.Tensor:
    """Talk2DINO's projection from the aligner's weights: Linear -> tanh -> Linear."""
    p = {k: {n: torch.from_numpy(np.asarray(v, np.float64)) for n, v in d.items()}
         for k, d in aligner.params.items()}
    hidden = torch.tanh(text @ p["dense_0"]["kernel"] + p["dense_0"]["bias"])
    return hidden @ p["dense_1"]["kernel"] + p["dense_1"]["bias"]


def _dino(model, window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """window (3, S, S) normalised -> patch tokens (P, D) after the final norm, CLS->patch logits (H, P)."""
    attention = model.encoder.layer[-1].attention
    captured = {}
    hook = attention.register_forward_pre_hook(
        lambda mod, args, kwargs: captured.update(x=args[0] if args else kwargs["hidden_states"]),
        with_kwargs=True)
    try:
        with torch.no_grad():
            out = model(pixel_values=window[None].float())
            x = captured["x"]
            heads = model.config.num_attention_heads
            q = attention.q_proj(x).view(1, x.shape[1], heads, -1).transpose(1, 2)
            k = attention.k_proj(x).view(1, x.shape[1], heads, -1).transpose(1, 2)
            logits = (q @ k.transpose(2, 3)) * attention.scaling  # (1, H, T, T)
    finally:
        hook.remove()
    first = 1 + model.config.num_register_tokens  # tokens: CLS, registers, patches
    return out.last_hidden_state[0, first:].double(), logits[0, :, 0, first:].double()


def _window_masks(model, aligner, text, window, activation, bg_clean):
    """One window (3, S, S) -> per-class masks (C, S, S) in activation space."""
    patches, logits = _dino(model, window)  # (P, D), (H, P)
    grid = window.shape[1] // 14
    unit = F.normalize(patches, dim=-1)
    taus = [F.normalize(_phi(aligner, t), dim=-1) for t in text]  # per class (S_c, D)
    cos = torch.stack([(unit @ tau.T).max(dim=1).values for tau in taus])  # (C, P): max over synonyms
    mask = torch.sigmoid(cos) if activation == "sigmoid" else torch.softmax(cos / 0.01, dim=0)
    if bg_clean:  # Talk2DINO's similarity_assignment_weighted, lambda 0.2
        text_mean = torch.stack([F.normalize(tau.mean(0), dim=-1) for tau in taus])  # (C, D)
        head_embed = F.normalize((logits[:, :, None] * patches[None]).mean(1), dim=-1)  # (H, D)
        weights = torch.softmax(text_mean @ head_embed.T, dim=-1)  # (C, H)
        attn = torch.softmax(weights @ logits / weights.sum(-1, keepdim=True), dim=-1)  # (C, P)
        lo, hi = attn.min(), attn.max()
        attn = (attn - lo) / torch.maximum(hi, hi - lo) * (mask.max() - mask.min()) + mask.min()
        mask = (mask + 0.2 * attn) / 1.2
    mask = mask.reshape(-1, 1, grid, grid).transpose(0, 1)  # (1, C, h, w)
    return F.interpolate(mask, size=window.shape[1:], mode="bilinear", align_corners=True)[0]


def _pamr(image: torch.Tensor, mask: torch.Tensor, iterations: int, dilations) -> torch.Tensor:
    """Araslanov & Roth's PAMR (LocalAffinityAbs / LocalAffinityCopy / LocalStDev), image (K, H, W)."""
    def shift_kernels(centre: bool) -> torch.Tensor:
        taps = [(i, j) for i in range(3) for j in range(3) if (i, j) != (1, 1)]
        weight = torch.zeros(8, 1, 3, 3, dtype=torch.float64)
        for n, (i, j) in enumerate(taps):
            weight[n, 0, i, j] = -1 if centre else 1
            if centre:
                weight[n, 0, 1, 1] = 1
        return weight

    def local(x, kernel):  # (B, K, H, W) -> (B, K, n·taps, H, W)
        b, k, h, w = x.shape
        x = x.reshape(b * k, 1, h, w)
        out = [F.conv2d(F.pad(x, [d] * 4, mode="replicate"), kernel, dilation=d) for d in dilations]
        return torch.cat(out, 1).reshape(b, k, -1, h, w)

    std_kernel = torch.eye(9, dtype=torch.float64).reshape(9, 1, 3, 3)
    x = image[None].double()
    x_std = local(x, std_kernel).std(2, keepdim=True)
    aff = -torch.abs(local(x, shift_kernels(True))) / (1e-8 + 0.1 * x_std)
    aff = torch.softmax(aff.mean(1, keepdim=True), dim=2)  # (1, 1, 8n, H, W)
    m = mask[None].double()
    for _ in range(iterations):
        m = (local(m, shift_kernels(False)) * aff).sum(2)
    return m[0]


def _normalised(image: np.ndarray, height: int, width: int) -> torch.Tensor:
    resized = np.asarray(Image.fromarray(image).resize((width, height), Image.Resampling.BICUBIC))
    x = (resized.astype(np.float32) / 255 - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)
    return torch.from_numpy(x).permute(2, 0, 1)  # (3, h, w)


_REFERENCES: dict[str, np.ndarray] = {}


def reference_for(towers, image, case) -> np.ndarray:
    """reference_scores of CASES[case] on the module's image, computed once per case."""
    if case not in _REFERENCES:
        _REFERENCES[case] = reference_scores(towers, image, CLASSES, **CASES[case])
    return _REFERENCES[case]


def reference_scores(towers, image, classes, *, slide=False, stride=None, activation="sigmoid",
                     background=0.55, bg_clean=False, pamr=False) -> np.ndarray:
    encoder, model = towers
    text = _text_features(encoder, classes)
    height, width = image.shape[:2]
    run = lambda win: _window_masks(model, encoder.aligner, text, win, activation, bg_clean)  # noqa: E731
    if slide:  # mmseg's slide_inference on the short-side-resized image
        scale = SIZE / min(height, width)
        rh, rw = (SIZE, int(width * scale)) if height <= width else (int(height * scale), SIZE)
        img = _normalised(image, rh, rw)
        stride = stride or SIZE // 2
        preds = torch.zeros(len(classes), rh, rw, dtype=torch.float64)
        count = torch.zeros(rh, rw, dtype=torch.float64)
        for hi in range(max(rh - SIZE + stride - 1, 0) // stride + 1):
            for wi in range(max(rw - SIZE + stride - 1, 0) // stride + 1):
                y2, x2 = min(hi * stride + SIZE, rh), min(wi * stride + SIZE, rw)
                y1, x1 = max(y2 - SIZE, 0), max(x2 - SIZE, 0)
                crop = img[:, y1:y2, x1:x2]
                ch, cw = crop.shape[1:]
                crop = F.pad(crop, (0, SIZE - cw, 0, SIZE - ch))  # zeros where the image is too small
                preds[:, y1:y2, x1:x2] += run(crop)[:, :ch, :cw]
                count[y1:y2, x1:x2] += 1
        masks = preds / count
    else:
        masks = run(_normalised(image, SIZE, SIZE))
    masks = F.interpolate(masks[None], size=(height, width), mode="bilinear", align_corners=True)[0]
    if pamr:
        rgb = torch.from_numpy(image.astype(np.float64)).permute(2, 0, 1)
        masks = _pamr(rgb, masks, 10, PAMR_DILATIONS)
    if background is not None:
        masks = torch.cat([torch.full((1, height, width), background, dtype=masks.dtype), masks])
    return masks.numpy()


# ----------------------------------------------------------------------------------------------- tests
CASES = {
    "whole_sigmoid": dict(),
    "whole_softmax_no_background": dict(activation="softmax", background=None),
    "slide_sigmoid_bg_clean": dict(slide=True, bg_clean=True),
    "slide_stride_14_softmax": dict(slide=True, stride=14, activation="softmax"),
    "slide_bg_clean_pamr": dict(slide=True, stride=21, bg_clean=True, pamr=True),
    "whole_pamr_softmax": dict(activation="softmax", pamr=True),
}


@pytest.mark.parametrize("case", list(CASES))
def test_segmenter_scores_equal_the_reference(towers, image, case):
    options = CASES[case]
    encoder, _ = towers
    segmenter = Segmenter(encoder, size=SIZE, templates=list(TEMPLATES), **options)
    result = segmenter(image, CLASSES)
    expected = reference_for(towers, image, case)
    assert result.scores.shape == expected.shape
    # measured on the CPU: 1.4e-7 (sigmoid) to 2.2e-6 (softmax at temperature 0.01, PAMR)
    np.testing.assert_allclose(result.scores, expected, atol=2e-5, rtol=0)
    # the classes disagree, so a wrong channel order or a dropped synonym shows
    spread = expected[-len(CLASSES):]
    assert (spread.max(0) - spread.min(0)).mean() > 1e-3
    np.testing.assert_array_equal(result.labels, expected.argmax(0))


class _OneImage(SegDataset):
    """The module's image as a dataset; its ground truth all ignored (only the saved labels are read)."""

    name = "one"

    def __init__(self, image, class_names, has_background):
        self.image, self.class_names, self.has_background = image, class_names, has_background
        self.ids = ["image"]

    def size(self, index):
        return self.image.shape[:2]

    def load(self, index):
        return Sample("image", self.image, np.full(self.image.shape[:2], 255, np.uint8))


@pytest.mark.parametrize("case", ["slide_bg_clean_pamr", "whole_softmax_no_background"])
def test_evaluation_labels_equal_the_reference(towers, image, case, tmp_path):
    """`eval.segmentation.evaluate` (the batched, sharded loop of `sedino eval seg`) under the segmenter's
    protocol: its saved label map is the reference's argmax."""
    options = CASES[case]
    encoder, _ = towers
    background = options.get("background", 0.55)
    cfg = EvalConfig(size=SIZE, templates=list(TEMPLATES), rescale="shortest-edge", resize_method="bicubic",
                     antialias=True, round_uint8=True, **options)
    names = ([["background"]] if background is not None else []) + CLASSES
    dataset = _OneImage(image, names, background is not None)
    method = build_method("dino-aligner", scored_classes(dataset, cfg), cfg, dinov2=encoder.dinov2,
                          clip=encoder.clip, aligner=encoder.aligner)
    evaluate(dataset, method, cfg, save_predictions=str(tmp_path), progress=False)
    labels = np.asarray(Image.open(tmp_path / "image.png"))
    np.testing.assert_array_equal(labels, reference_for(towers, image, case).argmax(0))
