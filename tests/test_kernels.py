"""The fused Pallas kernels against PyTorch, run through Pallas' interpreter on the CPU (the same program
the GPU compiles; its speed is measured by bench/pallas_kernels.py)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
import torch

from sedino_jax.errors import SedinoError
from sedino_jax.towers import kernels, layers


def test_gelu_from_erfc_matches_torch_and_the_float64_truth():
    x = np.concatenate([np.linspace(-12, 12, 20001), np.random.default_rng(0).normal(size=5000) * 3])
    x = x.astype(np.float32)
    got = np.asarray(kernels.gelu_erfc(jnp.asarray(x)), np.float64)
    # float64 truth through erfc, which keeps its precision in the far negative tail where 1 + erf cancels
    truth = np.array([v * 0.5 * math.erfc(-v / math.sqrt(2)) for v in x.astype(np.float64)])
    np.testing.assert_allclose(got, truth, rtol=2e-6, atol=5e-7)
    expected = torch.nn.functional.gelu(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, expected, rtol=2e-6, atol=1.5e-6)  # float32 rounding at |x| <= 12


@pytest.mark.parametrize("rows", [256, 300, 7])  # whole row blocks, an overhanging last block, one block
def test_dense_gelu_equals_torch(rows):
    rng = np.random.default_rng(rows)
    x = rng.normal(size=(rows, 128)).astype(np.float32)
    w = (rng.normal(size=(128, 512)) / np.sqrt(128)).astype(np.float32)
    b = (0.3 * rng.normal(size=512)).astype(np.float32)
    expected = torch.nn.functional.gelu(
        torch.from_numpy(x).double() @ torch.from_numpy(w).double() + torch.from_numpy(b).double()
    ).numpy()
    tiles = kernels.GemmTiles(block_m=128, block_n=256, block_k=64)
    got = kernels.dense_gelu(jnp.asarray(x), jnp.asarray(w), jnp.asarray(b), tiles=tiles, interpret=True)
    assert got.shape == (rows, 512) and got.dtype == jnp.float32
    assert np.abs(np.asarray(got) - expected).max() / np.abs(expected).max() <= 1e-5

    lead = kernels.dense_gelu(
        jnp.asarray(x).reshape(1, rows, 128), jnp.asarray(w), jnp.asarray(b), tiles=tiles
    )
    np.testing.assert_array_equal(np.asarray(lead)[0], np.asarray(got))  # leading axes are flattened
    tanh = kernels.dense_gelu(jnp.asarray(x), jnp.asarray(w), jnp.asarray(b), tiles=tiles, approximate=True)
    expected_tanh = torch.nn.functional.gelu(
        torch.from_numpy(x).double() @ torch.from_numpy(w).double() + torch.from_numpy(b).double(),
        approximate="tanh",
    ).numpy()
    assert np.abs(np.asarray(tanh) - expected_tanh).max() / np.abs(expected_tanh).max() <= 1e-5
    bf16 = kernels.dense_gelu(jnp.asarray(x, jnp.bfloat16), jnp.asarray(w), jnp.asarray(b), tiles=tiles)
    assert bf16.dtype == jnp.bfloat16
    assert np.abs(np.asarray(bf16, np.float64) - expected).max() / np.abs(expected).max() <= 2e-2


def test_dense_gelu_bad_shapes_and_names():
    x, w, b = jnp.zeros((4, 128)), jnp.zeros((128, 512)), jnp.zeros((512,))
    with pytest.raises(SedinoError, match=r"kernel \(K, N\).*x \(4, 64\), kernel \(128, 512\)"):
        kernels.dense_gelu(jnp.zeros((4, 64)), w, b)
    with pytest.raises(SedinoError, match="N a multiple of 128; got K=128, N=200"):
        kernels.dense_gelu(x, jnp.zeros((128, 200)), jnp.zeros((200,)))
    assert not kernels.dense_gelu_supported(100, 512) and kernels.dense_gelu_supported(128, 384)
    with pytest.raises(SedinoError, match="mlp_impl must be 'pallas' or 'xla', got 'triton'"):
        kernels.mlp_implementation("triton")
    with pytest.raises(SedinoError, match="norm_impl must be 'pallas' or 'xla', got 'cuda'"):
        kernels.norm_implementation("cuda")
    assert kernels.mlp_implementation() == "xla"  # the faster one, see its docstring


def test_norm_implementation_default_rule(monkeypatch):
    """Pallas only where it was measured faster: 16-bit compute, an NVIDIA GPU and a large batch of rows."""
    big = 256 * 257  # ViT-B/14 at batch 256, 224×224
    assert kernels.norm_implementation(dtype=jnp.bfloat16, rows=big) == "xla"  # no GPU here
    monkeypatch.setattr(layers, "nvidia_gpu_available", lambda: True)
    assert kernels.norm_implementation(dtype=jnp.bfloat16, rows=big) == "pallas"
    assert kernels.norm_implementation(dtype=jnp.float16, rows=kernels.PALLAS_NORM_MIN_ROWS) == "pallas"
    assert kernels.norm_implementation(dtype=jnp.bfloat16, rows=257) == "xla"  # batch 1: slower
    assert kernels.norm_implementation(dtype=jnp.float32, rows=big) == "xla"
    assert kernels.norm_implementation("xla", dtype=jnp.bfloat16, rows=big) == "xla"
    assert kernels.norm_implementation("pallas", dtype=jnp.float32, rows=1) == "pallas"


@pytest.mark.parametrize("residual", [jnp.float32, jnp.bfloat16])
def test_residual_layer_norm_equals_torch(residual):
    """x + γ·(branch + bias) and its LayerNorm (torch.nn.functional.layer_norm, eps 1e-6) in one pass;
    77 rows leave the last block of 8 overhanging; 384 = 3 × 128 columns are read in power-of-two chunks."""
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(7, 11, 384)), residual)
    branch = jnp.asarray(rng.normal(size=(7, 11, 384)), jnp.bfloat16)
    gamma = (1 + 0.3 * rng.normal(size=384)).astype(np.float32)
    scale, bias = (
        (1 + 0.2 * rng.normal(size=384)).astype(np.float32),
        (0.1 * rng.normal(size=384)).astype(np.float32),
    )
    branch_bias = (0.5 * rng.normal(size=384)).astype(np.float32)
    new_x, normed = kernels.residual_layer_norm(
        x,
        branch,
        jnp.asarray(gamma),
        {"scale": scale, "bias": bias},
        bias=jnp.asarray(branch_bias),
        eps=1e-6,
        out_dtype=jnp.float32,
    )
    assert new_x.dtype == residual and normed.shape == x.shape
    update = torch.from_numpy(np.asarray(branch, np.float32)) + torch.from_numpy(branch_bias)
    update = update * torch.from_numpy(gamma)
    if residual == jnp.bfloat16:  # the update is rounded to the residual dtype, then added in it
        expected_x = torch.from_numpy(np.asarray(x, np.float32)).bfloat16() + update.bfloat16()
    else:
        expected_x = torch.from_numpy(np.asarray(x, np.float32)) + update
    expected_x = expected_x.float()
    expected_h = torch.nn.functional.layer_norm(
        expected_x, (384,), torch.from_numpy(scale), torch.from_numpy(bias), eps=1e-6
    )
    np.testing.assert_allclose(np.asarray(new_x, np.float32), expected_x.numpy(), rtol=1e-6, atol=1e-6)
    # a bfloat16 sum is rounded on the GPU; XLA's CPU interpreter may keep it in float32 (excess precision)
    tol = 1e-5 if residual == jnp.float32 else 2e-2
    np.testing.assert_allclose(np.asarray(normed), expected_h.numpy(), rtol=tol, atol=tol)
    with pytest.raises(
        SedinoError, match=r"branch like x, gamma \(D,\); got x \(7, 11, 384\), branch \(11, 384\)"
    ):
        kernels.residual_layer_norm(
            x, branch[0], gamma, {"scale": scale, "bias": bias}, eps=1e-6, out_dtype=jnp.float32
        )


def test_kernels_lower_to_triton_for_a_gpu():
    """Without a GPU, lower both kernels for CUDA: every primitive in them must have a Triton lowering and
    every block a power-of-two shape (what the interpreter does not check). Compiling and timing them is
    bench/pallas_kernels.py's job on the GPU machine."""
    import jax
    from jax import export

    bf16, f32 = jnp.bfloat16, jnp.float32
    rows = jax.ShapeDtypeStruct((300, 768), bf16)
    vec = jax.ShapeDtypeStruct((768,), f32)
    triton_call = export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")

    def norm(x, branch, v):
        return kernels.residual_layer_norm(
            x, branch, v, {"scale": v, "bias": v}, bias=v, eps=1e-6, out_dtype=bf16, interpret=False
        )

    def mlp(x, w, b):
        return kernels.dense_gelu(x, w, b, interpret=False)

    for fn, args in (
        (norm, (rows, rows, vec)),
        (mlp, (rows, jax.ShapeDtypeStruct((768, 3072), bf16), jax.ShapeDtypeStruct((3072,), f32))),
    ):
        module = export.export(jax.jit(fn), platforms=["cuda"], disabled_checks=[triton_call])(*args)
        assert "__gpu$xla.gpu.triton" in module.mlir_module()
