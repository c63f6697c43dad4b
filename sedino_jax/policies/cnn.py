"""The `cnn` encoder: a ResNet-18-style convolutional trunk trained end to end with the policy head, from
scratch, as robomimic / Diffusion Policy do (GroupNorm instead of BatchNorm, spatial-softmax keypoints instead
of global average pooling), one trunk shared by every camera with a learned camera embedding.

    CnnEncoder(frames {camera: (B, H, W, 3) uint8}) -> tokens (B, C, D)    C cameras (in `cameras` order)

Per camera: pixels / 255 - 0.5 -> stem (conv k x k, stride 2, GroupNorm, ReLU, optional 3x3/2 max-pool) ->
4 stages of `blocks` basic residual blocks (two 3x3 convs with GroupNorm; the first block of a stage with
stride s and a 1x1 projection shortcut) -> (B, h, w, F) -> spatial softmax: a 1x1 conv to K keypoint maps,
a softmax over the h*w positions per map with a learned temperature, and each map's expected (x, y) in
[-1, 1] (B, K, 2) -> flattened (B, 2K) -> Dense D (+ the camera's embedding) -> LayerNorm. The head attends
over the C camera tokens like over a tower's patch tokens.

Sizes: `CnnConfig()` is ResNet-18 (widths 64-128-256-512, 2 blocks per stage, 7x7 stem with max-pool,
32 keypoints), the field's setting for 84-128 px images. `width` scales every stage's channels (0.25 gives
16-32-64-128, ~0.7 M params; at 64 px ~40 MFLOP per image instead of ~600), for training on a CPU in minutes.
GroupNorm uses channels // 16 groups (at least 1), robomimic's choice; `group_size` changes the 16.

`random_shift(rng, images, pad)` is DrQ's augmentation (robomimic's crop randomiser does the same up to
the border): pad every image by `pad` with edge replication and crop back at a random offset, per image.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from sedino_jax.errors import SedinoError


@dataclasses.dataclass(frozen=True)
class CnnConfig:
    """What rebuilds a `CnnEncoder` (stored in the policy checkpoint's config)."""

    cameras: tuple[str, ...] = ("agentview", "wrist")
    width: float = 1.0  # multiplies the ResNet-18 channels 64-128-256-512
    blocks: tuple[int, ...] = (2, 2, 2, 2)  # basic blocks per stage (ResNet-18)
    strides: tuple[int, ...] = (1, 2, 2, 2)  # first block's stride per stage
    stem_kernel: int = 7
    stem_pool: bool = True  # ResNet's 3x3 stride-2 max-pool after the stem
    group_size: int = 16  # GroupNorm groups = channels // group_size
    keypoints: int = 32  # spatial-softmax keypoints per camera
    dim: int = 64  # D of each camera's token

    def __post_init__(self):
        if not self.cameras:
            raise SedinoError("the cnn encoder needs at least one camera")
        if self.width <= 0 or self.keypoints < 1 or self.dim < 1 or len(self.blocks) != len(self.strides):
            raise SedinoError(
                f"bad cnn sizes: width {self.width}, keypoints {self.keypoints}, dim {self.dim}, "
                f"blocks {self.blocks} / strides {self.strides}"
            )

    @property
    def channels(self) -> tuple[int, ...]:
        """Channels of each stage: ResNet-18's 64 * 2^i scaled by `width` (at least one group's worth)."""
        return tuple(max(self.group_size, round(64 * 2**i * self.width)) for i in range(len(self.blocks)))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> CnnConfig:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def groups_for(channels: int, group_size: int = 16) -> int:
    """GroupNorm groups for `channels` (robomimic / Diffusion Policy: channels // 16)."""
    return max(1, channels // group_size)


def spatial_softmax(maps: jax.Array, temperature: jax.Array) -> jax.Array:
    """maps (B, h, w, K) -> expected keypoints (B, K, 2) as (x, y) in [-1, 1]: per map a softmax over the h*w
    positions of maps / temperature, and the mean of the pixel-centre coordinates under it (x left -> right
    from -1 to 1 over columns, y top -> bottom over rows, robomimic's linspace(-1, 1, n) grid)."""
    b, h, w, k = maps.shape
    logits = maps.astype(jnp.float32).reshape(b, h * w, k) / temperature
    attention = jax.nn.softmax(logits, axis=1)  # (B, h*w, K), sums to one over positions
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # (h*w, 2)
    return jnp.einsum("bpk,pc->bkc", attention, grid)  # (B, K, 2)


class SpatialSoftmax(nn.Module):
    """(B, h, w, F) -> (B, K, 2): a 1x1 conv to K maps, then `spatial_softmax` with a learned temperature."""

    keypoints: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        maps = nn.Conv(self.keypoints, (1, 1), name="maps")(x)  # (B, h, w, K)
        log_t = self.param("log_temperature", nn.initializers.zeros, ())  # temperature starts at 1
        return spatial_softmax(maps, jnp.exp(log_t))


class BasicBlock(nn.Module):
    """ResNet basic block with GroupNorm: x + f(x), with a 1x1 projection shortcut when the shape changes."""

    channels: int
    stride: int = 1
    group_size: int = 16

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        g = groups_for(self.channels, self.group_size)
        s = (self.stride, self.stride)
        y = nn.Conv(self.channels, (3, 3), s, padding=1, use_bias=False, name="conv1")(x)
        y = nn.relu(nn.GroupNorm(g, name="norm1")(y))
        y = nn.Conv(self.channels, (3, 3), padding=1, use_bias=False, name="conv2")(y)
        y = nn.GroupNorm(g, name="norm2")(y)
        if self.stride != 1 or x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1), s, use_bias=False, name="shortcut")(x)
            x = nn.GroupNorm(g, name="shortcut_norm")(x)
        return nn.relu(x + y)


class ResNetTrunk(nn.Module):
    """(B, H, W, 3) float -> keypoints (B, K, 2) of one image batch."""

    config: CnnConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.config
        ch = c.channels
        k = c.stem_kernel
        x = nn.Conv(ch[0], (k, k), (2, 2), padding=k // 2, use_bias=False, name="stem")(x)
        x = nn.relu(nn.GroupNorm(groups_for(ch[0], c.group_size), name="stem_norm")(x))
        if c.stem_pool:
            x = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        for i, (n, stride) in enumerate(zip(c.blocks, c.strides, strict=True)):
            for j in range(n):
                x = BasicBlock(ch[i], stride if j == 0 else 1, c.group_size, name=f"stage{i}_{j}")(x)
        return SpatialSoftmax(c.keypoints, name="keypoints")(x)  # (B, K, 2)


class CnnEncoder(nn.Module):
    """frames {camera: (B, H, W, 3) uint8} -> tokens (B, C, D), one per camera of `config.cameras`.

    One trunk for every camera (the cameras are stacked on the batch axis, so they share one convolution
    per layer), and a learned embedding per camera added to its token."""

    config: CnnConfig

    @nn.compact
    def __call__(self, frames: dict[str, jax.Array]) -> jax.Array:
        c = self.config
        missing = [cam for cam in c.cameras if cam not in frames]
        if missing:
            raise SedinoError(f"the cnn encoder needs the {missing[0]!r} camera's images")
        stack = jnp.stack([frames[cam] for cam in c.cameras], 1)  # (B, C, H, W, 3)
        b, n = stack.shape[:2]
        pixels = stack.reshape(b * n, *stack.shape[2:]).astype(jnp.float32) / 255.0 - 0.5
        keypoints = ResNetTrunk(c, name="trunk")(pixels)  # (B*C, K, 2)
        x = nn.Dense(c.dim, name="proj")(keypoints.reshape(b, n, -1))  # (B, C, D)
        x = x + self.param("camera_embed", nn.initializers.normal(0.02), (n, c.dim))
        return nn.LayerNorm(name="norm")(x)


def init_cnn_params(config: CnnConfig, image_size: int, seed: int = 0) -> dict:
    """Params of a `CnnEncoder` for square frames of `image_size`."""
    frames = {cam: jnp.zeros((1, image_size, image_size, 3), jnp.uint8) for cam in config.cameras}
    # jitted: op by op, the init of a ResNet costs a compile per layer
    return jax.jit(CnnEncoder(config).init)(jax.random.PRNGKey(seed), frames)["params"]


# ------------------------------------------------------------------------------------------ augmentation
def shift_images(images: jax.Array, offsets: jax.Array, pad: int) -> jax.Array:
    """images (B, H, W, C), offsets (B, 2) int (dy, dx) in [0, 2 * pad] -> (B, H, W, C): each image padded by
    `pad` with its edge pixels, then cropped back to H x W starting at row dy, column dx (dy = dx = pad is
    the identity)."""
    b, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")  # (B, H+2p, W+2p, C)
    crop = jax.vmap(lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1], 0), (h, w, c)))
    return crop(padded, offsets.astype(jnp.int32))


def random_shift(rng: jax.Array, images: jax.Array, pad: int) -> jax.Array:
    """DrQ's random shift: per image an offset uniform in [0, 2 * pad]^2 (`shift_images`). Pure in rng."""
    if pad <= 0:
        return images
    offsets = jax.random.randint(rng, (images.shape[0], 2), 0, 2 * pad + 1)  # (B, 2)
    return shift_images(images, offsets, pad)


def augment_frames(rng: jax.Array, frames: dict[str, jax.Array], pad: int) -> dict[str, jax.Array]:
    """`random_shift` of every camera's batch, with independent offsets (a key per camera, sorted names)."""
    keys = jax.random.split(rng, len(frames))
    return {cam: random_shift(k, frames[cam], pad) for k, cam in zip(keys, sorted(frames), strict=True)}


def parse_augment(spec: str | None) -> int:
    """`--augment` -> the shift pad: None / "none" -> 0; "shift:N" -> N (N >= 0)."""
    if spec is None or spec == "none":
        return 0
    kind, _, value = spec.partition(":")
    if kind != "shift" or not value.isdigit():
        raise SedinoError(f"--augment must be 'shift:N' (pixels, e.g. shift:4) or 'none', got {spec!r}")
    return int(value)


def parse_cameras(spec: str | Sequence[str]) -> tuple[str, ...]:
    """'agentview,wrist' -> ("agentview", "wrist")."""
    cams = tuple(c.strip() for c in (spec.split(",") if isinstance(spec, str) else spec) if c.strip())
    if not cams or len(set(cams)) != len(cams):
        raise SedinoError(f"--cameras must name distinct cameras, comma-separated, got {spec!r}")
    return cams


# ------------------------------------------------------------------------------------------ the seam
DEFAULT_CAMERAS = ("agentview", "wrist")  # what `sedino collect` records
DEFAULT_AUGMENT = "shift:4"  # encoder_options["augment"] when absent ("none" turns it off)
CNN_OPTIONS = tuple(f.name for f in dataclasses.fields(CnnConfig) if f.name != "cameras") + ("augment",)


def cnn_config(policy_config) -> CnnConfig:
    """The `CnnConfig` of a `PolicyConfig`: its cameras (default agentview + wrist) and the CnnConfig fields
    found in `encoder_options` (e.g. {"width": 0.25, "stem_pool": false}); "augment" is the trainer's."""
    options = dict(getattr(policy_config, "encoder_options", None) or {})
    unknown = sorted(set(options) - set(CNN_OPTIONS) - {"finetune_blocks"})
    if unknown:
        raise SedinoError(f"unknown cnn encoder options {unknown}; expected some of {', '.join(CNN_OPTIONS)}")
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items() if k in CNN_OPTIONS}
    fields.pop("augment", None)
    cameras = tuple(getattr(policy_config, "cameras", ()) or ()) or DEFAULT_CAMERAS
    return CnnConfig(cameras=cameras, **fields)


class CnnPolicyEncoder:
    """ "cnn" in `policies.encoders`: `CnnEncoder` trained with the head; tokens (B, cameras, dim). Frames
    of another side than the policy's `image_size` are resized to it (bilinear, antialiased) first; in
    training (`train=True`) every camera's batch is randomly shifted by `encoder_options["augment"]`
    (default `DEFAULT_AUGMENT`)."""

    name, trainable, privileged, frozen = "cnn", True, False, False

    def __init__(self, config=None):
        self.config = cnn_config(config)
        self.image_size = int(getattr(config, "image_size", 0) or 0)
        options = getattr(config, "encoder_options", None) or {}
        self.pad = parse_augment(options.get("augment", DEFAULT_AUGMENT))
        self.module = CnnEncoder(self.config)

    def cameras(self, config) -> tuple[str, ...]:
        return cnn_config(config).cameras

    def token_shape(self, config) -> tuple[int, int]:
        c = cnn_config(config)
        return len(c.cameras), c.dim

    def init(self, rng: jax.Array, config) -> dict:
        s = int(config.image_size)
        frames = {cam: jnp.zeros((1, s, s, 3), jnp.uint8) for cam in self.config.cameras}
        return jax.jit(self.module.init)(rng, frames)["params"]  # jitted: op by op, a compile per layer

    def apply(self, params, obs: dict, train: bool, rng: jax.Array | None) -> jax.Array:
        images = obs.get("images", {})
        frames = {}
        for cam in self.config.cameras:
            if cam not in images:
                raise SedinoError(f"the cnn encoder needs the {cam!r} camera's images")
            x = images[cam]  # (B, H, W, 3) uint8
            s = self.image_size
            if s and x.shape[1:3] != (s, s):
                x = jax.image.resize(x.astype(jnp.float32), (x.shape[0], s, s, 3), "bilinear")
                x = jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)
            frames[cam] = x
        if train and self.pad and rng is not None:
            frames = augment_frames(jax.random.fold_in(rng, 2), frames, self.pad)
        return self.module.apply({"params": params}, frames)
