"""The trainable visual encoders: the `cnn` encoder's GroupNorm and spatial softmax against numpy, the random
shift against a numpy crop, the streamed image batches against the npz demonstrations read with numpy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sedino_jax.errors import SedinoError
from sedino_jax.policies import cnn
from sedino_jax.policies.data import DemoDataset, EpisodeWriter


# ------------------------------------------------------------------------------------------ the CNN
def test_spatial_softmax_of_one_hot_maps_gives_the_hot_pixels_coordinates():
    h, w, k = 5, 7, 3
    hot = [(0, 0), (4, 6), (2, 3)]  # (row, column) per keypoint
    maps = np.zeros((1, h, w, k), np.float32)
    for i, (r, c) in enumerate(hot):
        maps[0, r, c, i] = 1.0
    # a small temperature makes the softmax one-hot: the keypoint is the hot pixel's centre on [-1, 1]
    got = np.asarray(cnn.spatial_softmax(jnp.asarray(maps), jnp.asarray(1e-3)))  # (1, K, 2)
    want = np.asarray([[-1 + 2 * c / (w - 1), -1 + 2 * r / (h - 1)] for r, c in hot])
    np.testing.assert_allclose(got[0], want, atol=1e-5)
    # at temperature 1: the softmax-weighted mean of the grid, written out with numpy
    rng = np.random.default_rng(0)
    maps = rng.normal(size=(2, h, w, k)).astype(np.float32)
    got = np.asarray(cnn.spatial_softmax(jnp.asarray(maps), jnp.asarray(0.7)))
    for b in range(2):
        for i in range(k):
            p = np.exp(maps[b, :, :, i] / 0.7)
            p /= p.sum()
            x = (p * np.linspace(-1, 1, w)[None, :]).sum()
            y = (p * np.linspace(-1, 1, h)[:, None]).sum()
            np.testing.assert_allclose(got[b, i], [x, y], atol=1e-5)


def test_groupnorm_of_a_block_normalises_groups_of_sixteen_channels():
    channels = 64
    block = cnn.BasicBlock(channels)
    x = jnp.asarray(np.random.default_rng(1).normal(2.0, 3.0, size=(2, 6, 6, channels)), jnp.float32)
    params = block.init(jax.random.PRNGKey(0), x)["params"]
    assert cnn.groups_for(channels) == 4 and cnn.groups_for(8) == 1
    # the first GroupNorm's output, taken from the block's intermediates
    _, state = block.apply({"params": params}, x, capture_intermediates=True, mutable=["intermediates"])
    conv = state["intermediates"]["conv1"]["__call__"][0]
    norm = np.asarray(state["intermediates"]["norm1"]["__call__"][0])
    c = np.asarray(conv).reshape(2, 6 * 6, 4, channels // 4)  # (B, positions, groups, channels per group)
    mean = c.mean(axis=(1, 3), keepdims=True)
    var = c.var(axis=(1, 3), keepdims=True)
    want = ((c - mean) / np.sqrt(var + 1e-6)).reshape(norm.shape)  # scale 1, bias 0 at init
    np.testing.assert_allclose(norm, want, atol=1e-4)


def test_encoder_gives_one_token_per_camera_and_uses_each_camera():
    # 32 px without the max-pool: a 4 x 4 map at the spatial softmax (ResNet's strides would leave 1 x 1)
    config = cnn.CnnConfig(width=0.125, keypoints=4, dim=8, stem_pool=False, strides=(1, 2, 2, 1))
    params = cnn.init_cnn_params(config, 32)
    rng = np.random.default_rng(2)
    frames = {c: jnp.asarray(rng.integers(0, 255, (3, 32, 32, 3)), jnp.uint8) for c in config.cameras}
    apply = jax.jit(lambda f: cnn.CnnEncoder(config).apply({"params": params}, f))
    tokens = apply(frames)
    assert tokens.shape == (3, 2, 8)
    # changing the wrist images changes the wrist token only
    other = dict(frames, wrist=jnp.asarray(rng.integers(0, 255, (3, 32, 32, 3)), jnp.uint8))
    moved = apply(other)
    np.testing.assert_array_equal(np.asarray(moved[:, 0]), np.asarray(tokens[:, 0]))
    assert np.abs(np.asarray(moved[:, 1] - tokens[:, 1])).max() > 1e-3
    with pytest.raises(SedinoError, match="wrist"):
        cnn.CnnEncoder(config).apply({"params": params}, {"agentview": frames["agentview"]})


# ------------------------------------------------------------------------------------------ augmentation
def _numpy_shift(images: np.ndarray, offsets: np.ndarray, pad: int) -> np.ndarray:
    b, h, w, _ = images.shape
    out = np.empty_like(images)
    for i in range(b):
        padded = np.pad(images[i], ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        dy, dx = offsets[i]
        out[i] = padded[dy : dy + h, dx : dx + w]
    return out


def test_random_shift_is_an_edge_padded_crop_per_image():
    rng = np.random.default_rng(3)
    images = rng.integers(0, 255, (6, 9, 11, 3)).astype(np.uint8)
    offsets = np.asarray([[0, 0], [8, 8], [4, 4], [0, 8], [8, 0], [3, 6]])
    got = np.asarray(cnn.shift_images(jnp.asarray(images), jnp.asarray(offsets), 4))
    np.testing.assert_array_equal(got, _numpy_shift(images, offsets, 4))
    np.testing.assert_array_equal(got[2], images[2])  # offset (pad, pad) is the identity
    # a shift of (dy, dx) = (8, 8) moves the content up-left by 4 pixels and repeats the last row/column
    np.testing.assert_array_equal(got[1, :5, :7], images[1, 4:, 4:])
    np.testing.assert_array_equal(got[1, -1, -1], images[1, -1, -1])
    # random_shift draws offsets in [0, 2 pad] per image from the key: equal to the numpy crop at those
    key = jax.random.PRNGKey(5)
    drawn = np.asarray(jax.random.randint(key, (6, 2), 0, 9))
    np.testing.assert_array_equal(
        np.asarray(cnn.random_shift(key, jnp.asarray(images), 4)), _numpy_shift(images, drawn, 4)
    )
    assert len({tuple(o) for o in drawn}) > 1  # per image, not one shift for the batch
    assert cnn.parse_augment("shift:4") == 4 and cnn.parse_augment(None) == 0
    with pytest.raises(SedinoError, match="shift:N"):
        cnn.parse_augment("crop:4")


# ------------------------------------------------------------------------------------------ streaming
SIZE = 8


def _demos(path, lengths=(7, 5, 9, 4, 6)):
    """Episodes with two cameras whose every pixel encodes (camera, episode, step), sharded every 10 steps."""
    writer = EpisodeWriter(path, ["agentview", "wrist"], SIZE, 0.05, shard_steps=10)
    rng = np.random.default_rng(0)
    for e, n in enumerate(lengths):
        steps = {
            "proprio": rng.normal(size=(n, 12)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, 5)).astype(np.float32),
            "image_agentview": rng.integers(0, 255, (n, SIZE, SIZE, 3)).astype(np.uint8),
            "image_wrist": rng.integers(0, 255, (n, SIZE, SIZE, 3)).astype(np.uint8),
        }
        writer.add(steps, suite="spatial", task_id=e % 2, instruction=f"task {e % 2}", seed=e, success=True)
    writer.close()
    return DemoDataset(path)


def _numpy_reference(path):
    """Every shard read with numpy, concatenated in shard order."""
    import json

    index = json.loads((path / "index.json").read_text())
    parts = [np.load(path / f"episodes-{i:05d}.npz") for i in range(index["num_shards"])]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0].files}


def test_streamed_batches_are_the_npz_frames_in_the_order_of_the_step_rows(tmp_path):
    from sedino_jax.policies.data import action_chunks
    from sedino_jax.policies.stream import FrameCache, stream_batches

    ds = _demos(tmp_path / "demos")
    assert ds.index["num_shards"] > 2  # rows cross shard borders
    ref = _numpy_reference(tmp_path / "demos")
    cache = FrameCache(ds, ["agentview", "wrist"], tmp_path / "cache")
    chunks, mask = action_chunks(ref["action"], ref["episode"], 3)
    per_episode = np.asarray([e["instruction_id"] for e in ds.episodes])
    batches = list(stream_batches(cache, start=2, end=9, batch_size=4, seed=7, horizon=3))
    assert len(batches) == 7
    for step, batch in zip(range(2, 9), batches, strict=True):
        # the rows of a step: the epoch permutation of (seed, epoch), sliced, written out with numpy
        per_epoch = len(ref["action"]) // 4
        epoch, i = divmod(step, per_epoch)
        rows = np.random.default_rng([7, epoch]).permutation(len(ref["action"]))[i * 4 : (i + 1) * 4]
        np.testing.assert_array_equal(batch["rows"], rows)
        for cam in ("agentview", "wrist"):
            np.testing.assert_array_equal(batch["images"][cam], ref[f"image_{cam}"][rows])
        np.testing.assert_array_equal(batch["proprio"], ref["proprio"][rows])
        np.testing.assert_array_equal(batch["actions"], chunks[rows])
        np.testing.assert_array_equal(batch["action_mask"], mask[rows])
        np.testing.assert_array_equal(batch["instruction_id"], per_episode[ref["episode"][rows]])
    # deterministic per (seed, step): a resumed stream from step 5 gives the same batches; another seed not
    again = list(stream_batches(cache, start=5, end=9, batch_size=4, seed=7, horizon=3))
    for a, b in zip(again, batches[3:], strict=True):
        np.testing.assert_array_equal(a["images"]["wrist"], b["images"]["wrist"])
    other = next(stream_batches(cache, start=2, end=3, batch_size=4, seed=8, horizon=3))
    assert not np.array_equal(other["rows"], batches[0]["rows"])
    # a second cache over the same directory reuses the files; a rewritten shard is decompressed again
    stamp = (tmp_path / "cache" / "image_wrist-00000.npy").stat().st_mtime_ns
    FrameCache(ds, ["wrist"], tmp_path / "cache")
    assert (tmp_path / "cache" / "image_wrist-00000.npy").stat().st_mtime_ns == stamp
    with pytest.raises(SedinoError, match="sideview"):
        FrameCache(ds, ["sideview"], tmp_path / "cache")
    # the trainer's source: the in-memory gather of the step's rows plus their frames, any step order
    from sedino_jax.policies.stream import StreamingSource

    def rows_of_step(step):
        return ds.batch_indices(step, 4, 7)

    source = StreamingSource(cache, rows_of_step, 4, lambda r: {"obs": {"rows": r}}, end=9)
    for step in (2, 3, 6, 4):
        batch = source(step)
        np.testing.assert_array_equal(batch["obs"]["rows"], rows_of_step(step))
        np.testing.assert_array_equal(batch["obs"]["images"]["wrist"], ref["image_wrist"][rows_of_step(step)])
    direct = source.gather(np.asarray([9, 0, 30]))
    np.testing.assert_array_equal(direct["obs"]["images"]["agentview"], ref["image_agentview"][[9, 0, 30]])


# ------------------------------------------------------------------------------------------ fine-tuning
def _tiny_sedino_towers():
    from sedino_jax.encoder.aligner import Aligner
    from sedino_jax.policies.features import Towers
    from sedino_jax.towers.clip import ClipConfig, ClipModel, ClipTextConfig, ClipVisionConfig, init_params
    from sedino_jax.towers.dinov2 import Dinov2Config, Dinov2Model

    dino = Dinov2Model.random(
        Dinov2Config(hidden_size=32, num_layers=3, num_heads=4, mlp_dim=64, num_register_tokens=4,
                     pos_grid=4),
        seed=1,
    )
    clip_config = ClipConfig(
        text=ClipTextConfig(width=32, mlp_dim=64, depth=1, num_heads=2),
        vision=ClipVisionConfig(image_size=32, patch_size=16, width=32, mlp_dim=64, depth=1, num_heads=2),
        projection_dim=16,
    )
    clip = ClipModel(clip_config, init_params(clip_config, 0))
    return Towers("sedino", clip=clip, dinov2=dino, aligner=Aligner.random(16, 32, seed=3), tower_size=28,
                  grid=2, max_tags=2)


def test_finetuning_updates_only_the_last_blocks_and_phi_at_their_own_rate():
    from types import SimpleNamespace

    import optax

    from sedino_jax.policies import encoders
    from sedino_jax.policies.finetune import FinetunedTowers
    from train.policy import PolicyTrainConfig
    from train.policy_loop import _optimizer

    towers = _tiny_sedino_towers()
    options = SimpleNamespace(encoder_options={"finetune_blocks": 1}, camera="agentview")
    enc = encoders.get("sedino", options)
    assert isinstance(enc, FinetunedTowers) and enc.trainable and not enc.frozen
    assert not encoders.get("sedino", SimpleNamespace(encoder_options={})).trainable  # K = 0: frozen towers
    enc.attach(towers)
    params = enc.init(jax.random.PRNGKey(0), options)
    rng = np.random.default_rng(4)
    frames = jnp.asarray(rng.integers(0, 255, (2, 28, 28, 3)), jnp.uint8)
    rows = jnp.asarray(towers.instruction_table(["put the red box on the plate", "open the drawer"]))
    obs = {"images": {"agentview": frames}, "rows": rows}
    # before any step: the frozen encoder's tokens
    tokens = jax.jit(lambda p: enc.apply(p, obs, False, None))(params)
    frozen = jax.jit(towers.features)(towers.params, frames, rows)
    np.testing.assert_allclose(np.asarray(tokens), np.asarray(frozen), atol=1e-5)
    target = jnp.asarray(rng.normal(size=tokens.shape), jnp.float32)

    def run(encoder_lr):
        config = PolicyTrainConfig(demos="", out="", lr=1e-3, encoder_lr=encoder_lr, steps=10, warmup=1)
        p = {"head": {"w": jnp.ones((3,))}, "encoder": params}
        tx, _ = _optimizer(config, p)
        state = tx.init(p)

        def loss(p):
            tokens = enc.apply(p["encoder"], obs, True, None)
            return jnp.mean((tokens - target) ** 2) + jnp.sum(p["head"]["w"] ** 2)

        @jax.jit
        def step(p, state):
            updates, state = tx.update(jax.grad(loss)(p), state, p)
            return optax.apply_updates(p, updates), state

        for _ in range(2):  # the warm-up's first rate is 0
            p, state = step(p, state)
        return p

    after = run(1e-2)
    full_before, full_after = towers.dinov2.params, enc.tower_params(after["encoder"])["dinov2"]
    for key in ("patch_embed", "cls_token", "pos_embed", "register_tokens"):
        for a, b in zip(jax.tree.leaves(full_before[key]), jax.tree.leaves(full_after[key]), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    leaves = jax.tree.leaves
    blocks = list(zip(leaves(full_before["blocks"]), leaves(full_after["blocks"]), strict=True))
    for a, b in blocks:
        np.testing.assert_array_equal(np.asarray(a[:2]), np.asarray(b[:2]))  # the first L - K = 2 blocks
    moved = [float(np.abs(np.asarray(a[2]) - np.asarray(b[2])).max()) for a, b in blocks]
    assert max(moved) > 1e-3  # the last block trains
    phi_moved = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in
                    zip(jax.tree.leaves(params["aligner"]), jax.tree.leaves(after["encoder"]["aligner"]),
                        strict=True))
    assert phi_moved > 1e-3
    # the encoder's own rate: Adam's steps scale with it (identical gradients), the head's do not
    slow = run(1e-4)
    delta = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in
             zip(jax.tree.leaves(params), jax.tree.leaves(slow["encoder"]), strict=True)]
    fast = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in
            zip(jax.tree.leaves(params), jax.tree.leaves(after["encoder"]), strict=True)]
    np.testing.assert_allclose(max(fast) / max(delta), 100.0, rtol=0.05)
    np.testing.assert_array_equal(np.asarray(slow["head"]["w"]), np.asarray(after["head"]["w"]))


# ------------------------------------------------------------------------------------------ the trainer
@pytest.mark.slow
def test_cnn_policy_trains_on_streamed_frames_resumes_exactly_and_loads(tmp_path):
    from sedino_jax.policies.features import Towers
    from sedino_jax.policies.model import PolicyModel
    from train.policy import PolicyTrainConfig, train_policy

    _demos(tmp_path / "demos")
    text_only = Towers("none", clip=_tiny_sedino_towers().clip, max_tags=2)

    def config(out):
        return PolicyTrainConfig(
            demos=str(tmp_path / "demos"), out=str(tmp_path / out), encoder="cnn", steps=4, batch_size=4,
            lr=1e-3, horizon=2, width=16, mlp_dim=16, save_every=2, val_fraction=0.0, ema=0.5,
            cameras=("agentview", "wrist"),
            encoder_options={"width": 0.125, "blocks": [1, 1, 1, 1], "keypoints": 4, "dim": 8,
                             "augment": "shift:2"},
        )

    full = train_policy(config("a"), towers=text_only, progress=False)
    first = train_policy(config("b"), towers=text_only, progress=False, stop_after=2)
    second = train_policy(config("b"), towers=text_only, progress=False, resume=True)
    assert second["start_step"] == 2
    np.testing.assert_allclose(first["losses"] + second["losses"], full["losses"], rtol=1e-6, atol=1e-7)
    assert (tmp_path / "a" / "frames" / "image_wrist-00000.npy").is_file()  # streamed, not loaded whole
    model = PolicyModel.load(tmp_path / "a", towers=text_only)
    assert model.config.all_cameras == ("agentview", "wrist")
    rng = np.random.default_rng(0)
    frames = {c: rng.integers(0, 255, (3, SIZE, SIZE, 3)).astype(np.uint8) for c in ("agentview", "wrist")}
    obs = {"images": frames, "proprio": np.zeros((3, 12), np.float32)}
    chunks = np.asarray(model.sample_actions(obs, ["task 0", "task 1", "task 0"]))
    assert chunks.shape == (3, 2, 5) and np.isfinite(chunks).all()
