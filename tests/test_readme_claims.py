"""Claims the README makes, one test each:

- `sedino convert dinov2 ... --verify` refuses a conversion that does not match PyTorch (exit 2, nothing
  written at OUT);
- open_clip files of GELU models convert with `--hidden-act gelu` and then equal a GELU Hugging Face
  `CLIPModel` (and without it they do not);
- the encoder's `mode="patch"` head similarity (Σ_p softmax(A_i)_p cos(v_p, φ(t))) against numpy;
- "the padding id never changes features": any ids after the end-of-text token give the same features.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sedino_jax.cli import main as sedino_main


def _rel(got, expected) -> float:
    got, expected = np.asarray(got, np.float64), np.asarray(expected, np.float64)
    return float(np.abs(got - expected).max() / np.abs(expected).max())


def _perturb(model, scale: float, seed: int = 0):
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn_like(p))
    return model.eval()


# ------------------------------------------------------------------------------------ --verify refusal
def test_verify_refuses_a_corrupted_conversion(tmp_path, monkeypatch, capsys):
    from transformers import Dinov2Config, Dinov2Model

    import weights_conversion.dinov2 as dinov2_conversion

    _perturb(Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                      intermediate_size=64, image_size=56, patch_size=14)), 0.1)\
        .save_pretrained(tmp_path / "hf")
    good = tmp_path / "good"
    assert sedino_main(["convert", "dinov2", str(tmp_path / "hf"), str(good), "--verify"]) == 0
    assert (good / "config.json").is_file()
    capsys.readouterr()

    real = dinov2_conversion.convert

    def corrupted(*args, **kwargs):  # one tensor wrong: the last MLP's output bias, shifted
        params, config = real(*args, **kwargs)
        bias = params["blocks"]["mlp"]["fc2"]["bias"] if "blocks" in params else None
        assert bias is not None, sorted(params)
        params["blocks"]["mlp"]["fc2"]["bias"] = np.asarray(bias) + 0.05
        return params, config

    monkeypatch.setattr(dinov2_conversion, "convert", corrupted)
    out = tmp_path / "out"
    assert sedino_main(["convert", "dinov2", str(tmp_path / "hf"), str(out), "--verify"]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("sedino convert: error:")]
    assert len(errors) == 1 and "verification failed" in errors[0] and "Traceback" not in err
    assert not out.exists() and not any(p.name.startswith("out") for p in tmp_path.iterdir())
    # without --verify the same corrupted conversion is written: the refusal came from the check
    assert sedino_main(["convert", "dinov2", str(tmp_path / "hf"), str(out)]) == 0
    assert out.exists()


# ------------------------------------------------------------------------------ open_clip --hidden-act
def test_open_clip_gelu_file_with_hidden_act_gelu(tmp_path, photos):
    from test_clip import _to_openai  # the HF -> OpenAI/open_clip renaming, written with torch ops
    from transformers import CLIPConfig, CLIPModel

    from sedino_jax import load_clip

    hf = _perturb(CLIPModel(CLIPConfig(
        text_config=dict(hidden_size=128, intermediate_size=256, num_hidden_layers=1, num_attention_heads=2,
                         hidden_act="gelu"),
        vision_config=dict(hidden_size=128, intermediate_size=256, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8, hidden_act="gelu"),
        projection_dim=64)), 0.05, seed=1)
    path = tmp_path / "open_clip_model.bin"
    torch.save({"state_dict": {"module." + k: v for k, v in _to_openai(hf).items()}}, path)
    outputs = {}
    for act in ("gelu", None):
        out = tmp_path / f"converted_{act}"
        flag = ["--hidden-act", act] if act else []
        assert sedino_main(["convert", "clip", str(path), str(out), *flag]) == 0
        model = load_clip(out)
        texts = ["a photo of a cat", "pick up the red block"]
        pixels = model.preprocess([photos["astronaut"], photos["coffee"]])
        ids = model.tokenize(texts)
        with torch.no_grad():
            ref_text = hf.get_text_features(input_ids=torch.from_numpy(ids.astype(np.int64)))
            ref_image = hf.get_image_features(pixel_values=torch.from_numpy(
                np.ascontiguousarray(np.asarray(pixels).transpose(0, 3, 1, 2))))
        ref_text = getattr(ref_text, "pooler_output", ref_text).numpy()
        ref_image = getattr(ref_image, "pooler_output", ref_image).numpy()
        outputs[act] = (_rel(model.encode_text(texts), ref_text), _rel(model.encode_image(pixels), ref_image))
    assert max(outputs["gelu"]) < 1e-5, outputs
    assert min(outputs[None]) > 1e-3, outputs  # quick_gelu, the default, is another model


# ----------------------------------------------------------------------------------- encoder mode patch
@pytest.fixture(scope="module")
def towers(tmp_path_factory):
    from transformers import CLIPConfig, CLIPModel, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    import sedino_jax
    from sedino_jax.encoder.aligner import Aligner

    root = tmp_path_factory.mktemp("claims")
    _perturb(Dinov2WithRegistersModel(Dinov2WithRegistersConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64, image_size=56,
        patch_size=14, num_register_tokens=4)), 0.3).save_pretrained(root / "dino")
    _perturb(CLIPModel(CLIPConfig(
        text_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=16),
        projection_dim=16)), 0.1).save_pretrained(root / "clip")
    return (sedino_jax.load_dinov2(root / "dino"), sedino_jax.load_clip(root / "clip"),
            Aligner.random(16, 32, act="gelu", seed=2))


def test_encoder_patch_mode_against_numpy(towers, photos):
    from scipy.special import erf

    from sedino_jax.encoder.encoder import SedinoEncoder

    dino, clip, aligner = towers
    encoder = SedinoEncoder(dino, clip, aligner, image_size=56, mode="patch", threshold=0.0)
    instructions = ["put the red mug on the plate", "open the top drawer"]
    out = encoder([photos["astronaut"], photos["coffee"]], instructions)
    v = np.asarray(out.arrays.patch_tokens, np.float64)  # (B, h, w, D)
    logits = np.asarray(out.arrays.cls_logits, np.float64)  # (B, H, P)
    batch, h, w, d = v.shape
    p = {k: {n: np.asarray(x, np.float64) for n, x in layer.items()} for k, layer in aligner.params.items()}
    expected_features = np.zeros_like(v)
    for b in range(batch):
        patches = v[b].reshape(h * w, d)
        unit = patches / np.linalg.norm(patches, axis=-1, keepdims=True)
        attention = np.exp(logits[b] - logits[b].max(-1, keepdims=True))
        attention /= attention.sum(-1, keepdims=True)  # (H, P)
        total = np.zeros(h * w)
        for j, tag in enumerate(out.tags[b]):
            t = np.asarray(clip.encode_text([tag]), np.float64)[0]
            x = t @ p["dense_0"]["kernel"] + p["dense_0"]["bias"]
            x = 0.5 * x * (1 + erf(x / np.sqrt(2)))  # exact GELU
            tau = x @ p["dense_1"]["kernel"] + p["dense_1"]["bias"]
            tau /= np.linalg.norm(tau)
            sims = attention @ (unit @ tau)  # (H,) Σ_p a_i,p cos(v_p, τ)
            np.testing.assert_allclose(out.similarities[b, j], sims, atol=1e-5)
            best = int(np.argmax(sims))
            assert out.head[b, j] == best
            runner_up = np.sort(sims)[-2]
            np.testing.assert_allclose(out.margin[b, j], sims[best] - runner_up, atol=1e-5)
            total += h * w * attention[best]  # margin >= 0 = threshold: the head's map, mean one
        expected_features[b] = (patches * total[:, None]).reshape(h, w, d)
    np.testing.assert_allclose(np.asarray(out.features), expected_features, rtol=1e-4, atol=1e-4)
    # "patch" and "embedding" are different rules: on these towers some similarity differs
    embedding = SedinoEncoder(dino, clip, aligner, image_size=56, mode="embedding")(
        [photos["astronaut"], photos["coffee"]], instructions)
    assert np.abs(embedding.similarities - out.similarities).max() > 1e-3


# ------------------------------------------------------------------------------------------ padding id
@pytest.mark.parametrize("eos_token_id", [2, 49407])  # argmax pooling (OpenAI configs) / first EOS
def test_padding_id_never_changes_features(eos_token_id):
    from transformers import CLIPConfig, CLIPModel

    from sedino_jax.towers.clip import ClipModule
    from sedino_jax.towers.tokenizer import tokenize

    hf = _perturb(CLIPModel(CLIPConfig(
        text_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                         eos_token_id=eos_token_id),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=16),
        projection_dim=16)), 0.1)
    import tempfile

    from weights_conversion.clip import convert
    with tempfile.TemporaryDirectory() as directory:
        hf.save_pretrained(directory)
        params, config = convert(directory)
    texts = ["a photo of a cat", "put the black bowl on the plate", ""]
    hf_ids = tokenize(texts)  # padded with 49407, Hugging Face's padding="max_length"
    zero_ids = tokenize(texts, pad_id=0)  # OpenAI / open_clip
    assert (hf_ids != zero_ids).any()
    rng = np.random.default_rng(0)
    random_ids = hf_ids.copy()  # any ids below the end-of-text id after it
    for row in random_ids:
        end = int(np.flatnonzero(row == 49407)[0])
        row[end + 1 :] = rng.integers(1, 49406, size=len(row) - end - 1)
    module = ClipModule(config)
    features = [np.asarray(module.apply({"params": params}, ids, method="encode_text")[0])
                for ids in (hf_ids, zero_ids, random_ids)]
    np.testing.assert_allclose(features[1], features[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(features[2], features[0], rtol=0, atol=1e-6)
    with torch.no_grad():  # and they are Hugging Face's features of the padded ids
        ref = hf.get_text_features(input_ids=torch.from_numpy(hf_ids.astype(np.int64)))
    assert _rel(features[0], getattr(ref, "pooler_output", ref).numpy()) < 1e-5
