"""Static configuration: frozen, hashable dataclasses and the paper's named configs.

Every dataclass here is immutable and hashable so that it can be a static argument of
`jax.jit` (or static pytree auxiliary data). Nothing here holds arrays.

Named configurations (``load_config(name)``):

* ``"a"`` … ``"j"`` — the paper's Table I (R2DM config H network at 64×1024, trained with
  the listed mask families; evaluation is 4× upsampling unless stated).
* ``"tiny"`` — a CPU-sized network of the same structure that trains at native 64-row
  resolution on azimuth crops and runs at full 64×1024 width: a residual model on the
  ``column_fill`` prior, x0-prediction with the L1 objective (so the untrained model samples
  the prior), ray drop out of the loss, DDIM (docs/QUALITY.md measures each; the shipped
  diffusion model adds a validity channel and half its samples at t = 1, the campaign plan
  ``campaigns/x0l1v.json``: its own stored config says so).
* ``"r2dm"`` — R2DM's unconditional model (loss over every pixel, as R2DM; see
  ``TrainConfig.unconditional_loss``), for the RePaint baseline.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, replace
from typing import Optional

from lidarup_jax.checks import one_of, positive_int

__all__ = [
    "ImageSpec",
    "ModelConfig",
    "DiffusionConfig",
    "MaskConfig",
    "TrainConfig",
    "Config",
    "CONFIG_NAMES",
    "load_config",
    "config_to_dict",
    "config_from_dict",
]

MASK_FAMILIES = ("simple", "jitter", "pepper", "upsample")
AUGMENTATIONS = ("roll", "flip")  # TrainConfig.augment


def _check_choices(config, **choices) -> None:
    """`lidarup_jax.checks.one_of` for each named field of ``config`` (messages name its class)."""
    for name, known in choices.items():
        one_of(getattr(config, name), known, name, where=type(config).__name__)


@dataclass(frozen=True)
class ImageSpec:
    """Range-image geometry ("spherical" projection of R2DM).

    Attributes:
      height, width: image size in pixels (rows = elevation, columns = azimuth).
      elevation_top_deg: elevation of row 0's upper edge in degrees (linear table).
      elevation_bottom_deg: elevation of the last row's lower edge in degrees.
      beam_elevations_deg: optional per-row elevation table (degrees, top row first) for
        sensors with non-uniform beams; ``None`` means the linear table.
      min_depth, max_depth: valid range interval in metres (inclusive).
      out_of_fov: points above the top row's cell or below the bottom row's: "clamp" (R2DM's
        ``clip(0, H - 1)``: they land in the top / bottom row; with a per-beam table that is
        the nearest beam, however far off) or "drop" (they are not projected).
      out_of_range: points outside [min_depth, max_depth]: "occlude" (R2DM: every point with a
        direction enters the nearest-wins z-buffer and a pixel whose nearest point is out of
        range is empty, so a return closer than min_depth hides the points behind it) or
        "drop" (such points are removed first; the pixel shows its nearest in-range point).
      reflectance_norm: "stored" (R2DM and the authors' code: reflectance as stored, in
        [0, 1]) or "minmax" (the paper's text: per scan, (r - min) / (max - min) over the
        points the projection keeps; 0 for every point when max == min).
    """

    height: int = 64
    width: int = 1024
    elevation_top_deg: float = 3.0
    elevation_bottom_deg: float = -25.0
    beam_elevations_deg: Optional[tuple[float, ...]] = None
    min_depth: float = 1.45
    max_depth: float = 80.0
    out_of_fov: str = "clamp"
    out_of_range: str = "occlude"
    reflectance_norm: str = "stored"

    def __post_init__(self):
        _check_choices(self, out_of_fov=("clamp", "drop"), out_of_range=("occlude", "drop"),
                       reflectance_norm=("stored", "minmax"))  # fmt: skip
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"ImageSpec: height and width must be positive, got {self.height}x{self.width}")
        if not self.elevation_top_deg > self.elevation_bottom_deg:
            raise ValueError("ImageSpec: elevation_top_deg must exceed elevation_bottom_deg")
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError("ImageSpec: need 0 <= min_depth < max_depth")
        if self.beam_elevations_deg is not None and len(self.beam_elevations_deg) != self.height:
            raise ValueError(
                f"ImageSpec: beam_elevations_deg has {len(self.beam_elevations_deg)} entries, height is {self.height}"
            )

    @property
    def fov_deg(self) -> float:
        return self.elevation_top_deg - self.elevation_bottom_deg


@dataclass(frozen=True)
class ModelConfig:
    """R2DM Efficient U-Net hyper-parameters (defaults = R2DM config H).

    Attributes:
      data_channels: channels of the range image (depth, reflectance) = 2.
      base_channels: width of level 1; level k has base_channels * channel_multipliers[k].
      channel_multipliers: one entry per resolution level (level 1 does not downsample).
      num_res_blocks: residual blocks per level: one int for every level, or a tuple with one
        count per level (R2DM's ``num_residual_blocks`` list; the up block of a level has as
        many as its down block). `blocks_per_level` always gives the tuple.
      attention_levels: per level, whether that level has self-attention (R2DM: lowest only).
      num_groups: GroupNorm groups; gn_eps: GroupNorm epsilon.
      num_heads: self-attention heads.
      coord_encoding: "fourier" (R2DM's spherical Fourier features) or "none".
      circular_padding: pad circularly along width (azimuth) in every conv / resampling.
      dropout: dropout rate inside residual blocks (R2DM: 0; only 0 is supported).
      compute_dtype: "float32" or "bfloat16" (params stay float32).
      prior: "none" (the paper: the network sees only the noisy, mask-blended image) or
        "column_fill": the network also sees `lidarup_jax.diffusion.prior.column_fill` of the known
        pixels (data_channels extra input channels) and the diffusion runs on the residual
        image - prior (a residual model; our CPU default, see docs/QUALITY.md).
      temb_channels: width of the time-embedding MLP (R2DM's ``temb_channels``); None means
        R2DM's default 4 * base_channels (see `time_embedding_channels`).
      conv_kernels: "auto" (the CPU conv kernels of `lidarup_jax.model.cpu_conv` on CPU backends,
        XLA's conv elsewhere) or "xla" (XLA's plain convolution and autodiff everywhere; the same
        parameters, and outputs equal up to float32 rounding).
      validity_channel: the diffusion runs on a third channel beside depth and reflectance,
        +1 where the pixel has a return and -1 where not (needs ``data_channels=3`` and a
        prior): the model then says where the sensor returns nothing, and its images are read
        with or without those drops (`lidarup_jax.diffusion.validity`). Images in and out of
        the sampler stay (depth, reflectance): ``image_channels`` = 2.
    """

    data_channels: int = 2
    base_channels: int = 64
    channel_multipliers: tuple[int, ...] = (1, 2, 4, 8)
    num_res_blocks: int | tuple[int, ...] = 3
    attention_levels: tuple[bool, ...] = (False, False, False, True)
    num_groups: int = 8
    gn_eps: float = 1e-6
    num_heads: int = 8
    coord_encoding: str = "fourier"
    circular_padding: bool = True
    dropout: float = 0.0
    compute_dtype: str = "float32"
    prior: str = "none"
    temb_channels: Optional[int] = None
    conv_kernels: str = "auto"
    validity_channel: bool = False

    def __post_init__(self):
        if isinstance(self.num_res_blocks, list):  # e.g. from JSON: keep the config hashable
            object.__setattr__(self, "num_res_blocks", tuple(self.num_res_blocks))
        n = self.num_res_blocks
        counts = n if isinstance(n, tuple) else (n,)
        if not counts:
            raise ValueError("ModelConfig: num_res_blocks must be a positive integer or a tuple of them, got ()")
        for v in counts:
            positive_int(v, f"num_res_blocks (a positive integer or a tuple of them: {n!r})", where="ModelConfig")
        if isinstance(n, tuple) and len(n) != len(self.channel_multipliers):
            raise ValueError(
                f"ModelConfig: num_res_blocks {n} needs one entry per level ({len(self.channel_multipliers)} levels)"
            )
        if self.temb_channels is not None:
            positive_int(self.temb_channels, "temb_channels (or None)", where="ModelConfig")
        _check_choices(self, prior=("none", "column_fill"), coord_encoding=("fourier", "none"),
                       compute_dtype=("float32", "bfloat16"), conv_kernels=("auto", "xla"))  # fmt: skip
        if len(self.attention_levels) != len(self.channel_multipliers):
            raise ValueError("ModelConfig: attention_levels needs one entry per channel multiplier")
        widths = [self.base_channels] + [self.base_channels * m for m in self.channel_multipliers]
        if any(w % self.num_groups for w in widths):
            raise ValueError(f"ModelConfig: every level's channels {widths} must be divisible by num_groups {self.num_groups}")
        for k, attn in enumerate(self.attention_levels):
            # the down block of level k attends at width C_{k+1}, its up block at C_k
            if attn and (widths[k + 1] % self.num_heads or widths[k] % self.num_heads):
                raise ValueError(
                    f"ModelConfig: num_heads {self.num_heads} must divide the attention widths "
                    f"{widths[k + 1]} and {widths[k]} of level {k}"
                )
        if self.dropout != 0.0:
            raise ValueError("ModelConfig: only dropout=0 is supported (as in R2DM config H)")
        if self.validity_channel and (self.data_channels != 3 or self.prior == "none"):
            raise ValueError("ModelConfig: validity_channel needs data_channels=3 (depth, reflectance, validity) and a prior")

    @property
    def image_channels(self) -> int:
        """Channels of the images the model takes and returns: 2 with a validity channel (it
        is derived from the depth on the way in and read on the way out), else data_channels."""
        return 2 if self.validity_channel else self.data_channels

    @property
    def num_levels(self) -> int:
        return len(self.channel_multipliers)

    @property
    def blocks_per_level(self) -> tuple[int, ...]:
        """Residual blocks of each level (down and up block alike), one entry per level."""
        n = self.num_res_blocks
        return n if isinstance(n, tuple) else (n,) * self.num_levels

    @property
    def time_embedding_channels(self) -> int:
        """Width of the time embedding MLP: ``temb_channels``, or R2DM's default 4 * base_channels."""
        return 4 * self.base_channels if self.temb_channels is None else self.temb_channels

    @property
    def input_channels(self) -> int:
        """Non-coordinate input channels of in_conv: the image, plus the prior if any."""
        return self.data_channels * (1 if self.prior == "none" else 2)


@dataclass(frozen=True)
class DiffusionConfig:
    """Continuous-time diffusion (VDM-style) with a cosine log-SNR schedule.

    Attributes:
      logsnr_min, logsnr_max: log-SNR bounds; t_min = atan(exp(-logsnr_max/2)),
        t_max = atan(exp(-logsnr_min/2)) so that lambda(0) = logsnr_max, lambda(1) = logsnr_min.
      min_snr_gamma: gamma of the min-SNR loss weight min(SNR, gamma)/SNR (None: no weighting).
      weight_mode: "batch_mean" (the authors' code: mean(loss) * mean(weight), a quirk of
        broadcasting) or "per_sample" (min-SNR as intended).
      clip_x0: clamp the predicted clean image to [-1, 1] in the sampler.
      clamp_output: clamp the final sample to [-1, 1], as the authors' sampling scripts do
        (`inpaint_and_save.py`, R2DM's `completion_demo.py`); the last step's noise can
        otherwise leave the range by ~2e-3. Known pixels are returned unchanged either way.
      sampler: "ancestral" (the code's default) or "ddim".
      prediction: what the network outputs: "eps" (the paper / R2DM: the noise) or "v"
        (v = alpha * eps - sigma * x0, Salimans & Ho 2022), whose clean-image estimate stays
        bounded at low SNR, so few-step sampling starts from a sensible x0; with "v" the loss
        is the v error weighted by (min(SNR, gamma) + 1) / (SNR + 1) (see
        `lidarup_jax.diffusion.schedule.loss_weight`); or "x0" (the clean image itself; with a
        residual model whose last layer starts at zero, the untrained model samples the prior, up
        to sigma(logsnr_max) times the last step's noise estimate).
    """

    logsnr_min: float = -15.0
    logsnr_max: float = 15.0
    min_snr_gamma: Optional[float] = 5.0
    weight_mode: str = "batch_mean"
    clip_x0: bool = True
    clamp_output: bool = True
    sampler: str = "ancestral"
    prediction: str = "eps"

    def __post_init__(self):
        _check_choices(self, prediction=("eps", "v", "x0"), weight_mode=("batch_mean", "per_sample"),
                       sampler=("ancestral", "ddim"))  # fmt: skip
        if not self.logsnr_min < self.logsnr_max:
            raise ValueError("DiffusionConfig: logsnr_min must be below logsnr_max")

    @property
    def t_min(self) -> float:
        return math.atan(math.exp(-0.5 * self.logsnr_max))

    @property
    def t_max(self) -> float:
        return math.atan(math.exp(-0.5 * self.logsnr_min))


@dataclass(frozen=True)
class MaskConfig:
    """Training masks (m = 1 on pixels to generate).

    Attributes:
      families: mask families mixed during training, from "simple", "jitter", "pepper",
        "upsample". An empty tuple means unconditional training (R2DM: m = 1 everywhere).
      upsample_factors: row-upsampling factors k; rows 0, k, 2k, ... are kept.
      simple_p: range of the per-row masking probability of simple lines.
      jitter_start_p: range of the per-row start probability of jitter lines.
      jitter_thickness: (min, max) thickness of a jitter line in rows.
      pepper_p: range of the per-pixel masking probability of pepper noise.
      mixing: "per_batch" (the code: one family per batch) or "per_sample".
      style: how the families are drawn. "code" (the authors' training code, the faithful
        default): with more than one family "simple" is never drawn (the code's mixed task
        list is complex/pepper/upsample), a jitter line of thickness t paints 2t rows around
        its walk, runs only over a random block of start rows [r0, r1) and columns
        [c0, c1) (r0 ~ U{0..H/2}, r1 ~ U{H/2..H-1}, likewise for columns), and walks as the
        code's `add_complex_sparsity` does; several upsample factors mean every integer
        from min to max (the code's 2-8x line, ``randint(2, 8)``). "text" (the paper's
        text): every listed family is drawn, jitter lines span the full width with
        thickness t rows, and k is drawn from `upsample_factors` as listed. See
        `drawn_families` and `lidarup_jax.diffusion.masks`.
    """

    families: tuple[str, ...] = ("upsample",)
    upsample_factors: tuple[int, ...] = (4,)
    simple_p: tuple[float, float] = (0.1, 0.8)
    jitter_start_p: tuple[float, float] = (0.1, 0.4)
    jitter_thickness: tuple[int, int] = (1, 2)
    pepper_p: tuple[float, float] = (0.1, 0.8)
    mixing: str = "per_batch"
    style: str = "code"

    def __post_init__(self):
        _check_choices(self, style=("code", "text"))
        if self.style == "code" and self.families and not self.drawn_families:
            raise ValueError(f"MaskConfig: style 'code' never draws 'simple' with other families; {self.families} leaves nothing")
        lo, hi = self.jitter_thickness
        if not 1 <= lo <= hi:
            raise ValueError(f"MaskConfig: jitter_thickness must be (min, max) with 1 <= min <= max, got {self.jitter_thickness}")
        for f in self.families:
            if f not in MASK_FAMILIES:
                raise ValueError(f"MaskConfig: unknown mask family {f!r}; known: {MASK_FAMILIES}")
        if "upsample" in self.families and not self.upsample_factors:
            raise ValueError("MaskConfig: upsample family needs at least one factor")
        for k in self.upsample_factors:
            positive_int(k, "every upsample factor", where="MaskConfig")
        _check_choices(self, mixing=("per_batch", "per_sample"))

    @property
    def unconditional(self) -> bool:
        return len(self.families) == 0

    @property
    def drawn_families(self) -> tuple[str, ...]:
        """The families training actually draws: `families`, less "simple" when style is
        "code" and there is more than one family (configs e/f then train on J+P+U, g on P+U,
        h on J+U)."""
        if self.style == "code" and len(self.families) > 1:
            return tuple(f for f in self.families if f != "simple")
        return self.families


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser and loop settings (defaults = R2DM config H).

    Attributes:
      batch_size: global batch size.
      learning_rate: peak learning rate of AdamW.
      adam_b1, adam_b2, adam_eps, weight_decay: AdamW hyper-parameters.
      warmup_steps: linear warm-up length; total_steps: end of the cosine decay to 0.
      grad_clip_norm: global gradient-norm clipping threshold (None: no clipping).
      ema_decay, ema_every, ema_start: EMA of weights, updated every `ema_every` steps after
        `ema_start` (before that the EMA copies the weights).
      ema_schedule: "ema_pytorch" (the authors' code, ema-pytorch 0.3.0: the EMA is touched on
        every `ema_every`-th step only, and after `ema_start` its decay ramps up as
        min(ema_decay, 1 - (1 + e)^(-2/3)), e = step - ema_start - 1; ≈ 0.80 at first) or
        "constant" (the fixed `ema_decay` from the first update on). See
        `lidarup_jax.diffusion.training.ema_rule`.
      unconditional_loss: loss region of an unconditional config (no mask families): "all"
        (R2DM: every pixel and channel, the squared error averaged over C*H*W) or "valid"
        (only pixels whose depth channel is > -1, summed over channels per pixel).
      crop_width: train on random azimuth crops of this many columns (None: full width).
      augment: input-pipeline augmentations, from "roll" (a random whole-column rotation in
        azimuth) and "flip" (a left-right mirror with probability 1/2); () (R2DM and the
        authors' code: none) for the paper configs.
      checkpoint_every, log_every, keep_checkpoints: loop bookkeeping.
      ignore_ray_drop: generated pixels whose ground truth is invalid (ray drop, no return)
        are left out of the loss and their target becomes the prior's value (a residual of 0),
        so a residual model learns to complete surfaces instead of sampling random drop-outs,
        which the ``masked`` protocol scores as 0 m points; pixels the prior leaves invalid
        (no valid known neighbour in the column, e.g. sky) stay invalid. Needs a prior.
      objective: "mse" (the squared error of the network output, weighted per
        `lidarup_jax.diffusion.schedule.loss_weight`: the paper's objective) or "l1_x0" (the
        absolute error of the clean-image estimate composed with the prior, depth in metres /
        ``L1_DEPTH_SCALE_M`` plus half the reflectance error, uniform over noise levels: the
        median, which the depth MAE rewards, instead of the mean; a truth without a return
        counts as 0 m unless ``ignore_ray_drop``).
      high_noise_fraction: the share of training samples drawn at t = 1 (pure noise) instead
        of uniformly in [0, 1): the first sampling step's clean-image estimate, which decides
        most of an x0-L1 model's accuracy, then gets more of the training signal.
    """

    batch_size: int = 8
    learning_rate: float = 1e-4
    adam_b1: float = 0.9
    adam_b2: float = 0.99
    adam_eps: float = 1e-8
    weight_decay: float = 0.0
    warmup_steps: int = 10_000
    total_steps: int = 300_000
    grad_clip_norm: Optional[float] = 1.0
    ema_decay: float = 0.995
    ema_every: int = 10
    ema_start: int = 10_000
    crop_width: Optional[int] = None
    augment: tuple[str, ...] = ()
    checkpoint_every: int = 5_000
    log_every: int = 100
    keep_checkpoints: int = 3
    ignore_ray_drop: bool = False
    ema_schedule: str = "ema_pytorch"
    unconditional_loss: str = "all"
    objective: str = "mse"
    high_noise_fraction: float = 0.0

    def __post_init__(self):
        for name, minimum in (("batch_size", 1), ("total_steps", 1), ("warmup_steps", 0), ("ema_every", 1), ("ema_start", 0)):
            positive_int(getattr(self, name), name, where="TrainConfig", minimum=minimum)
        _check_choices(self, ema_schedule=("ema_pytorch", "constant"))
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"TrainConfig: ema_decay must be in [0, 1), got {self.ema_decay}")
        _check_choices(self, unconditional_loss=("all", "valid"), objective=("mse", "l1_x0"))
        if not 0.0 <= self.high_noise_fraction <= 1.0:
            raise ValueError(f"TrainConfig: high_noise_fraction must lie in [0, 1], got {self.high_noise_fraction}")
        if isinstance(self.augment, list):  # e.g. from JSON: keep the config hashable
            object.__setattr__(self, "augment", tuple(self.augment))
        if isinstance(self.augment, str) or any(a not in AUGMENTATIONS for a in self.augment):
            raise ValueError(f"TrainConfig: augment must be a tuple of {AUGMENTATIONS}, got {self.augment!r}")
        if len(set(self.augment)) != len(self.augment):
            raise ValueError(f"TrainConfig: augment lists an augmentation twice: {self.augment!r}")


@dataclass(frozen=True)
class Config:
    """A complete experiment: image geometry, network, diffusion, masks, training.

    Attributes:
      name: configuration name.
      eval_ratio: the row-upsampling ratio this config is evaluated at (paper: 4).
      sample_steps: default number of sampling steps (paper: 8).
    """

    name: str = "c"
    image: ImageSpec = field(default_factory=ImageSpec)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    masks: MaskConfig = field(default_factory=MaskConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval_ratio: int = 4
    sample_steps: int = 8

    def __post_init__(self):
        levels = self.model.num_levels
        factor = 2 ** (levels - 1)
        width = self.train.crop_width or self.image.width
        for what, n in (("height", self.image.height), ("width", self.image.width), ("crop_width", width)):
            if n % factor:
                raise ValueError(f"Config {self.name!r}: image {what} {n} must be divisible by {factor} ({levels} levels)")
        if self.train.crop_width is not None and self.train.crop_width > self.image.width:
            raise ValueError("Config: crop_width exceeds image width")
        if self.train.ignore_ray_drop and self.model.prior == "none":
            raise ValueError(f"Config {self.name!r}: ignore_ray_drop needs a prior (model.prior)")
        if self.model.prior != "none" and self.masks.unconditional:
            raise ValueError(f"Config {self.name!r}: a prior needs conditional training (mask families)")


def _paper(name: str, families: tuple[str, ...], factors: tuple[int, ...]) -> Config:
    return Config(name=name, masks=MaskConfig(families=families, upsample_factors=factors))


def _tiny() -> Config:
    return Config(
        name="tiny",
        # our recipe projects as the shipped model was trained: out-of-FOV / out-of-range points dropped
        image=ImageSpec(out_of_fov="drop", out_of_range="drop"),
        model=ModelConfig(
            base_channels=16,
            channel_multipliers=(1, 2, 4, 4),
            num_res_blocks=1,
            attention_levels=(False, False, False, True),
            num_heads=4,
            prior="column_fill",
        ),
        # x0 prediction with the L1 objective (issue 29's recipe trials): the residual starts at 0,
        # so the untrained model samples `fill`, and training moves it toward the median truth
        diffusion=DiffusionConfig(prediction="x0", sampler="ddim"),
        train=TrainConfig(
            objective="l1_x0",
            batch_size=8,
            learning_rate=2e-3,
            warmup_steps=50,
            total_steps=200,  # the README main job: a few CPU minutes; the shipped recipe passes --steps 4500
            ema_decay=0.99,
            ema_every=1,
            ema_start=50,
            crop_width=128,
            checkpoint_every=100,
            log_every=10,
            ignore_ray_drop=True,
            ema_schedule="constant",
            augment=("roll", "flip"),
        ),
    )


_FACTORIES = {
    "a": lambda: _paper("a", ("upsample",), (2, 4, 8)),
    "b": lambda: _paper("b", ("upsample",), (2,)),
    "c": lambda: _paper("c", ("upsample",), (4,)),
    "d": lambda: _paper("d", ("upsample",), (8,)),
    "e": lambda: _paper("e", ("simple", "jitter", "pepper", "upsample"), (4,)),
    "f": lambda: _paper("f", ("simple", "jitter", "pepper", "upsample"), (2, 4, 8)),
    "g": lambda: _paper("g", ("simple", "pepper", "upsample"), (4,)),
    "h": lambda: _paper("h", ("simple", "jitter", "upsample"), (4,)),
    "i": lambda: _paper("i", ("jitter", "upsample"), (4,)),
    # J is C trained on KITTI-360 + KITTI raw + SynLiDAR: the difference is the data.
    "j": lambda: _paper("j", ("upsample",), (4,)),
    "r2dm": lambda: Config(name="r2dm", masks=MaskConfig(families=(), upsample_factors=(4,))),
    "tiny": _tiny,
}

CONFIG_NAMES = tuple(_FACTORIES)


def load_config(name: str, **overrides) -> Config:
    """Return the named configuration, or one stored as JSON.

    Args:
      name: one of ``CONFIG_NAMES`` (case-insensitive), or the path of a ``.json`` file
        holding ``config_to_dict(cfg)`` (e.g. a custom geometry or network size).
      **overrides: top-level fields to replace (e.g. ``train=TrainConfig(...)``).

    Raises:
      ValueError: for an unknown name (listing the known ones) or an unreadable/invalid file.
    """
    key = str(name).strip().lower()
    if key.endswith(".json"):
        cfg = _load_json_config(str(name))
    elif key not in _FACTORIES:
        raise ValueError(f"unknown config {name!r}; known configs: {', '.join(CONFIG_NAMES)} (or a path to a .json config)")
    else:
        cfg = _FACTORIES[key]()
    return replace(cfg, **overrides) if overrides else cfg


def _load_json_config(path: str) -> Config:
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"config file {path}: cannot be read as JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"config file {path}: expected a JSON object")
    try:
        return config_from_dict(data)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"config file {path}: {exc}") from exc


def config_to_dict(cfg: Config) -> dict:
    """Plain JSON-serialisable dict of a Config (tuples become lists)."""
    return dataclasses.asdict(cfg)


def _tuplify(value):
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


def config_from_dict(d: dict) -> Config:
    """Inverse of `config_to_dict`; unknown keys raise a ValueError naming them."""
    parts = {"image": ImageSpec, "model": ModelConfig, "diffusion": DiffusionConfig, "masks": MaskConfig, "train": TrainConfig}
    kwargs = {}
    known = {f.name for f in dataclasses.fields(Config)}
    for k, v in d.items():
        if k not in known:
            raise ValueError(f"config: unknown field {k!r}")
        if k in parts:
            sub_known = {f.name for f in dataclasses.fields(parts[k])}
            bad = set(v) - sub_known
            if bad:
                raise ValueError(f"config.{k}: unknown field(s) {sorted(bad)}")
            kwargs[k] = parts[k](**{kk: _tuplify(vv) for kk, vv in v.items()})
        else:
            kwargs[k] = v
    return Config(**kwargs)
