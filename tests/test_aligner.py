"""The aligner φ against PyTorch layers, its checkpoint round trip, and `sedino convert aligner`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sedino_jax import load_aligner
from sedino_jax.checkpoint import load_config
from sedino_jax.cli import main as sedino_main
from sedino_jax.encoder.aligner import Aligner, AlignerConfig
from sedino_jax.errors import ConversionError, SedinoError

TEXT_DIM, VISION_DIM = 24, 40


def _torch_mlp(aligner: Aligner) -> torch.nn.Module:
    act = {"gelu": torch.nn.GELU(), "tanh": torch.nn.Tanh()}[aligner.config.act]
    first = torch.nn.Linear(TEXT_DIM, VISION_DIM)
    second = torch.nn.Linear(VISION_DIM, VISION_DIM)
    with torch.no_grad():
        for layer, name in ((first, "dense_0"), (second, "dense_1")):
            layer.weight.copy_(torch.from_numpy(np.asarray(aligner.params[name]["kernel"]).T.copy()))
            layer.bias.copy_(torch.from_numpy(np.asarray(aligner.params[name]["bias"]).copy()))
    return torch.nn.Sequential(first, act, second)


@pytest.mark.parametrize("act", ["gelu", "tanh"])
def test_aligner_matches_torch_mlp(act):
    aligner = Aligner.random(TEXT_DIM, VISION_DIM, act=act, seed=3)
    # give the biases values so they are exercised
    rng = np.random.default_rng(0)
    for name in ("dense_0", "dense_1"):
        aligner.params[name]["bias"] = rng.standard_normal(VISION_DIM).astype(np.float32)
    text = rng.standard_normal((5, TEXT_DIM)).astype(np.float32)
    ours = np.asarray(aligner(text))
    with torch.no_grad():
        ref = _torch_mlp(aligner)(torch.from_numpy(text)).numpy()
    assert ours.shape == (5, VISION_DIM)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def test_aligner_checkpoint_round_trip(tmp_path):
    aligner = Aligner.random(TEXT_DIM, VISION_DIM, act="tanh", seed=1)
    aligner.save(tmp_path / "phi")
    config = load_config(tmp_path / "phi")
    assert config == {"family": "aligner", "text_dim": TEXT_DIM, "vision_dim": VISION_DIM, "act": "tanh",
                      "hidden_layers": 1}
    assert AlignerConfig.from_dict(config) == AlignerConfig(TEXT_DIM, VISION_DIM, "tanh", 1)
    loaded = load_aligner(tmp_path / "phi")
    text = np.random.default_rng(1).standard_normal((3, TEXT_DIM)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(loaded(text)), np.asarray(aligner(text)))


def test_aligner_bad_config_and_wrong_family(tmp_path):
    with pytest.raises(SedinoError, match="activation"):
        AlignerConfig(8, 8, act="swish")
    from sedino_jax.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "other", {"w": np.zeros(2, np.float32)}, {"family": "dinov2"})
    with pytest.raises(SedinoError, match="holds a 'dinov2' model, expected 'aligner'"):
        load_aligner(tmp_path / "other")


def _talk2dino_state(legacy: bool) -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    first, second = torch.nn.Linear(TEXT_DIM, VISION_DIM), torch.nn.Linear(VISION_DIM, VISION_DIM)
    hidden = "linear_layer2" if legacy else "hidden_layers.0"
    return {
        "linear_layer.weight": first.weight.detach().clone(),
        "linear_layer.bias": first.bias.detach().clone(),
        f"{hidden}.weight": second.weight.detach().clone(),
        f"{hidden}.bias": second.bias.detach().clone(),
        "attn_weights": torch.rand(12),  # Talk2DINO's static head weighting, unused by SeDINO
    }


@pytest.mark.parametrize("legacy", [False, True])
def test_convert_talk2dino_projection(tmp_path, legacy, capsys):
    state = _talk2dino_state(legacy)
    torch.save(state, tmp_path / "proj.pth")
    rc = sedino_main(["convert", "aligner", str(tmp_path / "proj.pth"), str(tmp_path / "phi"), "--verify"])
    assert rc == 0
    assert "verify" in capsys.readouterr().out
    aligner = load_aligner(tmp_path / "phi")
    assert aligner.config.act == "tanh" and aligner.config.hidden_layers == 1
    text = torch.randn(4, TEXT_DIM)
    hidden = "linear_layer2" if legacy else "hidden_layers.0"
    with torch.no_grad():  # Talk2DINO's project_clip_txt: linear -> tanh -> linear
        x = torch.nn.functional.linear(text, state["linear_layer.weight"], state["linear_layer.bias"])
        ref = torch.nn.functional.linear(torch.tanh(x), state[f"{hidden}.weight"], state[f"{hidden}.bias"])
    np.testing.assert_allclose(np.asarray(aligner(text.numpy())), ref.numpy(), rtol=1e-5, atol=1e-5)


def test_convert_rejects_misshaped_projection(tmp_path, capsys):
    state = _talk2dino_state(False)
    state["hidden_layers.0.bias"] = torch.zeros(VISION_DIM + 1)
    torch.save(state, tmp_path / "bad.pth")
    rc = sedino_main(["convert", "aligner", str(tmp_path / "bad.pth"), str(tmp_path / "phi")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "hidden_layers.0.bias" in err and "(41,)" in err and "(40,)" in err
    torch.save({"foo.weight": torch.zeros(2, 2)}, tmp_path / "other.pth")
    from weights_conversion.aligner import convert_state_dict

    with pytest.raises(ConversionError, match="linear_layer.weight"):
        convert_state_dict({"foo.weight": np.zeros((2, 2), np.float32)})
