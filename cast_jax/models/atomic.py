"""The diffusion atomic policy pi_a(a_{t:t+H} | atomic command, o_{t-C+1..t}) (NoMaD-style).

    images [B, T, h, w, 3] uint8 --preprocess--> EfficientNet per frame (batch and time folded into one axis,
        unfolded back) --> frame tokens [B, T, D]
    command ids [B] (learned embedding per atomic command) or UTF-8 bytes [B, L] (byte transformer)
        --> command token [B, 1, D]
    [frame tokens; command token] + positions --> transformer (missing frames masked) --> mean --> context [B, D]
    noisy chunk x_t [B, H, A], timestep t [B], context --> 1-D temporal UNet (FiLM) or MLP-ResNet --> noise [B, H, A]

Every layer acts on one sample at a time (GroupNorm/LayerNorm, no batch statistics), so a sample never
depends on the batch it is in. `preprocess_images` is the one image transform of training and sampling.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cast_jax.atomic_commands import ATOMIC_COMMANDS
from cast_jax.models import diffusion
from cast_jax.models.efficientnet import SIZES, EfficientNet, EfficientNetConfig, same_padding

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
COMMAND_ENCODERS = ("embedding", "text")
DENOISERS = ("unet", "mlp")


@dataclasses.dataclass(frozen=True)
class AtomicModelConfig:
    """Architecture and input layout of the atomic policy (stored with checkpoints).

    Attributes:
      encoder: EfficientNet size ("b0", "b2", ...); encoder_width / encoder_depth override its multipliers.
      input_size: (height, width) of the uint8 frames the policy takes; image_size: what the encoder sees
        after a center crop to `crop_aspect` (width / height, None = no crop) and a resize.
      context: frames per observation (context frames + the current one), oldest first.
      command_encoder: "embedding" (one learned vector per entry of `commands`) or "text" (UTF-8 bytes,
        up to `max_command_bytes`, through a small transformer: free-form commands).
      use_command: False trains the command-blind control (a fixed learned token replaces the command).
      denoiser: "unet" (1-D temporal UNet over the chunk, `unet_dims` per level) or "mlp" (MLP-ResNet).
      diffusion_steps: training timesteps of the squared-cosine schedule.
    """

    encoder: str = "b0"
    encoder_width: float | None = None
    encoder_depth: float | None = None
    encoder_head_channels: int = 1280
    input_size: tuple[int, int] = (96, 96)
    image_size: tuple[int, int] = (96, 96)
    crop_aspect: float | None = None
    context: int = 3
    horizon: int = 8
    action_dim: int = 2
    embed_dim: int = 128
    fusion_layers: int = 4
    fusion_heads: int = 4
    command_encoder: str = "embedding"
    commands: tuple[str, ...] = ATOMIC_COMMANDS
    max_command_bytes: int = 64
    text_layers: int = 2
    use_command: bool = True
    denoiser: str = "unet"
    unet_dims: tuple[int, ...] = (64, 128, 256)
    unet_kernel: int = 5
    norm_groups: int = 8
    mlp_width: int = 512
    mlp_blocks: int = 3
    time_embed_dim: int = 64
    diffusion_steps: int = 15

    def __post_init__(self):
        for name, value, allowed in (("encoder", self.encoder, tuple(SIZES)),
                                     ("command_encoder", self.command_encoder, COMMAND_ENCODERS),
                                     ("denoiser", self.denoiser, DENOISERS)):
            if value not in allowed:
                raise ValueError(f"AtomicModelConfig.{name}={value!r}: expected one of {allowed}")
        if self.context < 1 or self.horizon < 1 or self.diffusion_steps < 1:
            raise ValueError("context, horizon and diffusion_steps must be >= 1")
        levels = len(self.unet_dims)
        if self.denoiser == "unet" and self.horizon % 2 ** (levels - 1):
            raise ValueError(f"a {levels}-level UNet halves the horizon {levels - 1} times: horizon "
                             f"{self.horizon} must be divisible by {2 ** (levels - 1)}")
        if self.command_encoder == "embedding" and len(set(self.commands)) != len(self.commands):
            raise ValueError(f"commands must be distinct, got {self.commands}")

    @property
    def encoder_config(self) -> EfficientNetConfig:
        width, depth = SIZES[self.encoder]
        return EfficientNetConfig(width=self.encoder_width or width, depth=self.encoder_depth or depth,
                                  head_channels=self.encoder_head_channels, groups=self.norm_groups)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AtomicModelConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"AtomicModelConfig: unknown fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# --- inputs ---------------------------------------------------------------------------------------------


def encode_commands(commands: Sequence[str], config: AtomicModelConfig) -> np.ndarray:
    """Command strings -> the model's command input: int32 [B] ids, or uint8 [B, max_command_bytes] (0 = pad).

    Raises ValueError naming the command for an unknown atomic command or an over-long text command.
    """
    if isinstance(commands, str):
        raise TypeError("commands must be a sequence of strings, one per sample, not a single string")
    if config.command_encoder == "embedding":
        ids = []
        for c in commands:
            if c not in config.commands:
                raise ValueError(f"unknown atomic command {c!r}; this policy knows {list(config.commands)}")
            ids.append(config.commands.index(c))
        return np.asarray(ids, np.int32).reshape(len(ids))
    out = np.zeros((len(commands), config.max_command_bytes), np.uint8)
    for i, c in enumerate(commands):
        data = c.strip().encode("utf-8")
        if not data or len(data) > config.max_command_bytes or 0 in data:
            raise ValueError(f"command {c!r}: text commands need 1..{config.max_command_bytes} UTF-8 bytes, no NUL")
        out[i, : len(data)] = np.frombuffer(data, np.uint8)
    return out


def check_images(images: np.ndarray | jax.Array, config: AtomicModelConfig) -> None:
    """Raises ValueError unless images are uint8 [B, context, *input_size, 3]."""
    expected = (config.context, *config.input_size, 3)
    if images.dtype != np.uint8 or images.ndim != 5 or tuple(images.shape[1:]) != expected:
        problem = "too few frames" if images.ndim == 5 and images.shape[1] < config.context else "wrong layout"
        raise ValueError(f"images: expected uint8 [B, {config.context}, {config.input_size[0]}, "
                         f"{config.input_size[1]}, 3] (context frames oldest first, then the current one), "
                         f"got {images.dtype} {tuple(images.shape)} ({problem})")


def preprocess_images(images: jax.Array, config: AtomicModelConfig) -> jax.Array:
    """uint8 [..., h, w, 3] -> float32 [..., *image_size, 3]: center crop, resize, ImageNet normalization."""
    x = images.astype(jnp.float32) / 255.0
    h, w = x.shape[-3:-1]
    if config.crop_aspect is not None:
        if w / h > config.crop_aspect:
            cw = round(h * config.crop_aspect)
            x = x[..., :, (w - cw) // 2 : (w - cw) // 2 + cw, :]
        else:
            ch = round(w / config.crop_aspect)
            x = x[..., (h - ch) // 2 : (h - ch) // 2 + ch, :, :]
    if tuple(x.shape[-3:-1]) != tuple(config.image_size):
        x = jax.image.resize(x, (*x.shape[:-3], *config.image_size, 3), method="linear", antialias=True)
    return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


# --- modules --------------------------------------------------------------------------------------------


class TransformerBlock(nn.Module):
    """Pre-LN self-attention + MLP over [B, N, D]; `mask` [B, N] marks real tokens."""

    num_heads: int
    mlp_ratio: int = 4

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        attn_mask = None if mask is None else nn.make_attention_mask(mask, mask)
        x = x + nn.MultiHeadDotProductAttention(self.num_heads, deterministic=True)(nn.LayerNorm()(x),
                                                                                      mask=attn_mask)
        h = nn.gelu(nn.Dense(self.mlp_ratio * x.shape[-1])(nn.LayerNorm()(x)))
        return x + nn.Dense(x.shape[-1])(h)


class CommandEncoder(nn.Module):
    """Command ids [B] or bytes [B, L] -> command token [B, D]."""

    config: AtomicModelConfig

    @nn.compact
    def __call__(self, command: jax.Array) -> jax.Array:
        cfg, d = self.config, self.config.embed_dim
        if not cfg.use_command:  # the command-blind control: the same learned token for every sample
            return jnp.broadcast_to(self.param("blind", nn.initializers.normal(0.02), (d,)), (command.shape[0], d))
        if cfg.command_encoder == "embedding":
            return nn.Embed(len(cfg.commands), d, name="embedding")(command)
        mask = command > 0
        x = nn.Embed(256, d, name="bytes")(command.astype(jnp.int32))
        x = x + self.param("positions", nn.initializers.normal(0.02), (cfg.max_command_bytes, d))[: x.shape[1]]
        for i in range(cfg.text_layers):
            x = TransformerBlock(cfg.fusion_heads, name=f"block{i}")(x, mask)
        x = nn.LayerNorm()(x)
        w = mask[..., None].astype(x.dtype)
        return (x * w).sum(1) / jnp.maximum(w.sum(1), 1.0)


class ContextEncoder(nn.Module):
    """Frames [B, T, *image_size, 3] (preprocessed) + command -> context vector [B, D].

    `image_mask` [B, T] (True = real frame) hides context frames missing before an episode's start (or
    dropped) from attention and from the pooled context; None = all real.
    """

    config: AtomicModelConfig

    @nn.compact
    def __call__(self, frames: jax.Array, command: jax.Array, image_mask: jax.Array | None = None) -> jax.Array:
        cfg = self.config
        b, t = frames.shape[:2]
        features = EfficientNet(cfg.encoder_config, name="encoder")(frames.reshape(b * t, *frames.shape[2:]))
        frame_tokens = nn.Dense(cfg.embed_dim, name="frame_proj")(features).reshape(b, t, cfg.embed_dim)
        command_token = CommandEncoder(cfg, name="command")(command)[:, None]
        x = jnp.concatenate([frame_tokens, command_token], axis=1)
        x = x + self.param("positions", nn.initializers.normal(0.02), (t + 1, cfg.embed_dim))
        if image_mask is None:
            image_mask = jnp.ones((b, t), bool)
        mask = jnp.concatenate([image_mask.astype(bool), jnp.ones((b, 1), bool)], axis=1)  # the command is real
        for i in range(cfg.fusion_layers):
            x = TransformerBlock(cfg.fusion_heads, name=f"fusion{i}")(x, mask)
        w = mask[..., None].astype(x.dtype)
        return (nn.LayerNorm(name="fusion_norm")(x) * w).sum(1) / w.sum(1)


def mish(x: jax.Array) -> jax.Array:
    """x * tanh(softplus(x)) with one exp: tanh(log(1 + e)) = n / (n + 2), n = e (e + 2), e = exp(x), where
    exp, log1p and tanh took XLA's CPU code twice as long (the UNet's elementwise ops, every denoising step)."""
    e = jnp.exp(jnp.minimum(x, 20.0))  # tanh(softplus(x)) is 1 in float32 beyond 20
    n = e * (e + 2.0)
    return jnp.where(x < 20.0, x * n / (n + 2.0), x)


def timestep_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal embedding: [B] int -> [B, dim]."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10_000.0) * jnp.arange(half) / max(half - 1, 1))
    angles = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def temporal_conv(x: jax.Array, kernel: jax.Array, stride: int = 1, transpose: bool = False) -> jax.Array:
    """"SAME" 1-D convolution x [B, H, C_in], kernel [k, C_in, C_out] -> [B, H / stride (H * stride when
    `transpose`), C_out]: `lax.conv_general_dilated` (`lax.conv_transpose` with transpose_kernel=False), equal
    up to float rounding.

    Computed as one matmul of x with every tap's weights side by side, [C_in, k * C_out], whose per-tap
    outputs are then shifted into place and summed (one elementwise fusion): where the kernel is longer than
    the chunk (kernel 5 over the UNet's 4- and 2-step levels) XLA swaps a convolution's operands, and its CPU
    backend runs that up to an order of magnitude slower. Taps that read only padding are skipped (they add zeros).
    """
    k, h = kernel.shape[0], x.shape[1]
    if transpose:  # a convolution over the input dilated by the stride, padded as lax.conv_transpose pads "SAME"
        dilation, stride = stride, 1
        pad_len = k + dilation - 2
        low = k - 1 if dilation > k - 1 else math.ceil(pad_len / 2)
        pad = (low, pad_len - low)
        out = h * dilation
    else:
        dilation = 1
        out, pad = same_padding(h, k, stride)
    real = np.zeros(h + (h - 1) * (dilation - 1) + sum(pad), bool)
    real[pad[0] : pad[0] + (h - 1) * dilation + 1 : dilation] = True
    window = lambda i: slice(i, i + (out - 1) * stride + 1, stride)
    taps = [i for i in range(k) if real[window(i)].any()]
    first, last = taps[0], taps[-1]
    per_tap = jnp.einsum("bhc,kcd->bhkd", x, kernel[first : last + 1])  # the dilation's zeros give zeros
    per_tap = jax.lax.pad(per_tap, jnp.zeros((), x.dtype), ((0, 0, 0), (*pad, dilation - 1), (0, 0, 0), (0, 0, 0)))
    return sum(per_tap[:, window(i), i - first] for i in range(first, last + 1))


class TemporalConv(nn.Module):
    """[B, H, C_in] -> [B, H', features], "SAME" padding: `temporal_conv` with the parameters (names, shapes,
    initializers) of `nn.Conv(features, (k,), strides=stride)`, or of `nn.ConvTranspose(features, (k,),
    strides=(stride,))` when `transpose`."""

    features: int
    kernel_size: int
    stride: int = 1
    transpose: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (self.kernel_size, x.shape[-1], self.features),
                            jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return temporal_conv(x, kernel, self.stride, self.transpose) + bias


class ConvBlock(nn.Module):
    """[B, H, C_in] -> [B, H, channels]: conv, GroupNorm, Mish."""

    channels: int
    kernel: int
    groups: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = TemporalConv(self.channels, self.kernel, name="Conv_0")(x)
        return mish(nn.GroupNorm(num_groups=math.gcd(self.groups, self.channels))(x))


class ResidualBlock(nn.Module):
    """[B, H, C_in], condition [B, E] -> [B, H, channels]; FiLM (scale, shift) from the condition."""

    channels: int
    kernel: int
    groups: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        h = ConvBlock(self.channels, self.kernel, self.groups)(x)
        scale, shift = jnp.split(nn.Dense(2 * self.channels)(mish(cond))[:, None], 2, axis=-1)
        h = ConvBlock(self.channels, self.kernel, self.groups)(h * (1 + scale) + shift)
        skip = x if x.shape[-1] == self.channels else TemporalConv(self.channels, 1, name="Conv_0")(x)
        return h + skip


class UNet1D(nn.Module):
    """Temporal UNet (Diffusion Policy): x [B, H, A], condition [B, E] -> [B, H, A]."""

    dims: tuple[int, ...]
    kernel: int
    groups: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        out_dim = x.shape[-1]
        block = lambda c: ResidualBlock(c, self.kernel, self.groups)
        skips = []
        for i, c in enumerate(self.dims):
            x = block(c)(block(c)(x, cond), cond)
            if i < len(self.dims) - 1:
                skips.append(x)
                x = TemporalConv(c, 3, stride=2, name=f"down{i}")(x)
        x = block(self.dims[-1])(block(self.dims[-1])(x, cond), cond)
        for i in reversed(range(len(self.dims) - 1)):
            x = TemporalConv(self.dims[i], 4, stride=2, transpose=True, name=f"up{i}")(x)
            x = jnp.concatenate([x, skips[i]], axis=-1)
            x = block(self.dims[i])(block(self.dims[i])(x, cond), cond)
        x = ConvBlock(self.dims[0], self.kernel, self.groups)(x)
        return TemporalConv(out_dim, 1, name="out")(x)


class MLPResNet(nn.Module):
    """x [B, H, A], condition [B, E] -> [B, H, A] through pre-LN residual MLP blocks."""

    width: int
    blocks: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        b, horizon, dim = x.shape
        h = nn.Dense(self.width)(jnp.concatenate([x.reshape(b, -1), cond], axis=-1))
        for _ in range(self.blocks):
            h = h + nn.Dense(self.width)(mish(nn.Dense(4 * self.width)(nn.LayerNorm()(h))))
        return nn.Dense(horizon * dim)(mish(nn.LayerNorm()(h))).reshape(b, horizon, dim)


class AtomicPolicyNet(nn.Module):
    """`encode(frames, command) -> context [B, D]`, `denoise(x_t, t, context) -> noise [B, H, A]`."""

    config: AtomicModelConfig

    def setup(self):
        cfg = self.config
        self.context_encoder = ContextEncoder(cfg)
        self.time_mlp = [nn.Dense(4 * cfg.time_embed_dim), nn.Dense(cfg.time_embed_dim)]
        if cfg.denoiser == "unet":
            self.denoiser = UNet1D(cfg.unet_dims, cfg.unet_kernel, cfg.norm_groups)
        else:
            self.denoiser = MLPResNet(cfg.mlp_width, cfg.mlp_blocks)

    def encode(self, frames: jax.Array, command: jax.Array, image_mask: jax.Array | None = None) -> jax.Array:
        return self.context_encoder(frames, command, image_mask)

    def denoise(self, x: jax.Array, t: jax.Array, context: jax.Array) -> jax.Array:
        temb = self.time_mlp[1](mish(self.time_mlp[0](timestep_embedding(t, self.config.time_embed_dim))))
        return self.denoiser(x, jnp.concatenate([temb, context], axis=-1))

    def __call__(self, frames: jax.Array, command: jax.Array, x: jax.Array, t: jax.Array,
                 image_mask: jax.Array | None = None) -> jax.Array:
        return self.denoise(x, t, self.encode(frames, command, image_mask))


# --- pure functions of (params, batch) ------------------------------------------------------------------


def init_params(config: AtomicModelConfig, rng: jax.Array) -> Any:
    """Random parameters (jittable, e.g. under `jax.eval_shape`)."""
    b = 1
    frames = jnp.zeros((b, config.context, *config.image_size, 3), jnp.float32)
    if config.command_encoder == "embedding":
        command = jnp.zeros((b,), jnp.int32)
    else:
        command = jnp.ones((b, config.max_command_bytes), jnp.uint8)
    x = jnp.zeros((b, config.horizon, config.action_dim), jnp.float32)

    def init(r: jax.Array) -> Any:
        # Initializers draw from an RBG key derived from `rng`: compiling one threefry draw per parameter
        # takes minutes on a CPU, RBG draws seconds; the result is still a pure function of `rng`.
        key = jax.random.wrap_key_data(jax.random.bits(r, (4,), jnp.uint32), impl="rbg")
        return AtomicPolicyNet(config).init(key, frames, command, x, jnp.zeros((b,), jnp.int32))["params"]

    return jax.jit(init)(rng)


def denoising_loss(
    config: AtomicModelConfig, params: Any, images: jax.Array, command: jax.Array, actions: jax.Array, rng: jax.Array,
    image_mask: jax.Array | None = None,
) -> jax.Array:
    """Per-sample epsilon-prediction loss [B]: images uint8 [B, T, h, w, 3], actions [B, H, A] in [-1, 1],
    image_mask [B, T] bool (None = every frame real)."""
    model = AtomicPolicyNet(config)
    schedule = diffusion.squared_cosine_schedule(config.diffusion_steps)
    t_rng, noise_rng = jax.random.split(rng)
    b = actions.shape[0]
    t = jax.random.randint(t_rng, (b,), 0, schedule.num_steps)
    noise = jax.random.normal(noise_rng, actions.shape, jnp.float32)
    x_t = diffusion.add_noise(schedule, actions, noise, t)
    predicted = model.apply({"params": params}, preprocess_images(images, config), command, x_t, t, image_mask)
    return jnp.mean((predicted - noise) ** 2, axis=(1, 2))


def sample_chunks(
    config: AtomicModelConfig,
    params: Any,
    images: jax.Array,
    command: jax.Array,
    keys: jax.Array,
    timesteps: np.ndarray,
    eta: float,
    image_mask: jax.Array | None = None,
) -> jax.Array:
    """Normalized action chunks [B, H, A] in [-1, 1], one per-sample key each ([B] keys); image_mask as in
    `denoising_loss`."""
    model = AtomicPolicyNet(config)
    schedule = diffusion.squared_cosine_schedule(config.diffusion_steps)
    context = model.apply({"params": params}, preprocess_images(images, config), command, image_mask,
                          method=AtomicPolicyNet.encode)
    denoise = lambda x, t: model.apply({"params": params}, x, t, context, method=AtomicPolicyNet.denoise)
    return diffusion.sample(denoise, schedule, keys, (config.horizon, config.action_dim), timesteps, eta)
