"""A PyTorch twin of the project's Efficient U-Net, for side-by-side timing (issue 16).

Written from `lidarup_jax.model.unet` / `lidarup_jax.model.denoiser` (the same arithmetic, laid
out the way a PyTorch user would write it: NCHW modules, ``nn.Conv2d`` / ``nn.Linear`` /
``F.group_norm`` / ``F.scaled_dot_product_attention``), with its weights loaded from our
`ModelParams`. It is a benchmark tool, not part of the package: it needs ``torch`` (an optional
extra) and nothing in ``lidarup_jax`` imports it.

    model = twin_from_params(params)                 # torch.nn.Module, float32, eval mode
    eps = model(x_nchw, log_snr)                     # (B, C, H, W) == denoise(params, x_nhwc, log_snr)
    model = model.to(memory_format=torch.channels_last)   # the channels-last variant
    dense = twin_sample_inpaint(model, x_known, mask, steps=8, diffusion=params.config.diffusion)

Layout: tensors are NCHW (``channels_last`` is only a memory format; the shapes stay NCHW).
Module names follow our parameter tree (``down_1.res_0.conv1`` is ``down_1/res_0/conv1``), so a
state dict is our tree with ``kernel`` -> ``weight`` (HWIO -> OIHW, (in, out) -> (out, in)) and
GroupNorm ``scale`` -> ``weight``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "TwinUNet",
    "twin_from_params",
    "state_dict_from_weights",
    "randomized_weights",
    "twin_sample_inpaint",
    "TwinTrainer",
]

_RESIDUAL_SCALE = 1.0 / math.sqrt(2.0)


# ----------------------------------------------------------------------------- pure ops
def _circular_w(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Wrap ``pad`` columns around the width (last axis) of an NCHW tensor."""
    return torch.cat([x[..., -pad:], x, x[..., :pad]], dim=-1) if pad else x


def _pad_h(x: torch.Tensor) -> torch.Tensor:
    """One zero row above and below (axis 2)."""
    return F.pad(x, (0, 0, 1, 1))


def _fir_down(x: torch.Tensor, circular: bool) -> torch.Tensor:
    """(B,C,H,W) -> (B,C,H/2,W/2): [1,3,3,1]/8 at stride 2 per axis after padding 1 each side."""
    h, w = x.shape[-2:]
    if h % 2 or w % 2:
        raise ValueError(f"TwinUNet: FIR downsampling needs even sizes, got {h}x{w}")
    p = _pad_h(x)
    p = (p[:, :, 0:h:2] + p[:, :, 3 : h + 3 : 2]) * 0.125 + (p[:, :, 1 : h + 1 : 2] + p[:, :, 2 : h + 2 : 2]) * 0.375
    p = _circular_w(p, 1) if circular else F.pad(p, (1, 1))
    return (p[..., 0:w:2] + p[..., 3 : w + 3 : 2]) * 0.125 + (p[..., 1 : w + 1 : 2] + p[..., 2 : w + 2 : 2]) * 0.375


def _fir_up_axis(x: torch.Tensor, dim: int, circular: bool) -> torch.Tensor:
    """x2 along ``dim``: out[2i] = x[i-1]/4 + 3x[i]/4, out[2i+1] = 3x[i]/4 + x[i+1]/4."""
    n = x.shape[dim]
    if dim == 3 and circular:
        p = _circular_w(x, 1)
    else:
        p = F.pad(x, (1, 1) if dim == 3 else (0, 0, 1, 1))
    prev, nxt = p.narrow(dim, 0, n), p.narrow(dim, 2, n)
    x75 = x * 0.75
    y = torch.stack([prev * 0.25 + x75, x75 + nxt * 0.25], dim=dim + 1)
    shape = list(x.shape)
    shape[dim] = 2 * n
    return y.reshape(shape)


def _fir_up(x: torch.Tensor, circular: bool) -> torch.Tensor:
    return _fir_up_axis(_fir_up_axis(x, 2, False), 3, circular)


def _timestep_embedding(log_snr: torch.Tensor, channels: int) -> torch.Tensor:
    half = channels // 2
    freqs = torch.exp(-math.log(10_000.0) / (half - 1) * torch.arange(half, dtype=torch.float32, device=log_snr.device))
    arg = log_snr.float()[:, None] * freqs[None, :]
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)


def _fourier_features(coords: np.ndarray, height: int, width: int) -> torch.Tensor:
    """(H, W, 2) radians -> (1, 2 (L_h + L_w), H, W) [sin, cos] of angle * 2^k (our encoding)."""
    lh, lw = int(math.ceil(math.log2(height))), int(math.ceil(math.log2(width)))
    c = torch.from_numpy(np.array(coords, np.float32))
    ang = torch.cat([c[..., :1] * torch.exp2(torch.arange(lh, dtype=torch.float32)),
                     c[..., 1:2] * torch.exp2(torch.arange(lw, dtype=torch.float32))], dim=-1)
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1).permute(2, 0, 1)[None].contiguous()


# ----------------------------------------------------------------------------- modules
class Conv(nn.Conv2d):
    """Stride-1 'same' conv: zeros along H, circular along W (``circular``) or zeros."""

    def __init__(self, cin: int, cout: int, k: int = 3, circular: bool = True):
        self.circ = circular and k > 1
        super().__init__(cin, cout, k, padding=(k // 2, 0 if self.circ else k // 2))

    def forward(self, x):
        return super().forward(_circular_w(x, self.kernel_size[1] // 2) if self.circ else x)


class ResBlock(nn.Module):
    """GN -> SiLU -> conv -> AdaGN(temb) -> SiLU -> conv; (skip(x) + h) / sqrt(2)."""

    def __init__(self, cin: int, cout: int, temb: int, groups: int, eps: float, circular: bool):
        super().__init__()
        self.groups, self.eps, self.cout = groups, eps, cout
        self.norm1 = nn.GroupNorm(groups, cin, eps)
        self.conv1 = Conv(cin, cout, 3, circular)
        self.adagn = nn.Linear(temb, 2 * cout)
        self.conv2 = Conv(cout, cout, 3, circular)
        self.skip = Conv(cin, cout, 1) if cin != cout else None

    def forward(self, x, temb_act):
        h = self.conv1(F.silu(self.norm1(x)))
        mod = self.adagn(temb_act)[:, :, None, None]
        scale, shift = mod[:, : self.cout], mod[:, self.cout :]
        h = F.group_norm(h, self.groups, None, None, self.eps) * (1.0 + scale) + shift
        h = self.conv2(F.silu(h))
        skip = x if self.skip is None else self.skip(x)
        return (skip + h) * _RESIDUAL_SCALE


class SelfAttention(nn.Module):
    """GN -> multi-head self-attention over all H*W positions -> (x + attn) / sqrt(2)."""

    def __init__(self, channels: int, heads: int, groups: int, eps: float):
        super().__init__()
        self.heads = heads
        self.norm = nn.GroupNorm(groups, channels, eps)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out_proj = nn.Linear(channels, channels)

    def forward(self, x):
        b, c, hh, ww = x.shape
        d = c // self.heads
        tokens = self.norm(x).flatten(2).transpose(1, 2)  # (B, N, C)
        q, k, v = self.qkv(tokens).reshape(b, hh * ww, 3, self.heads, d).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, hh * ww, c)
        a = self.out_proj(a).transpose(1, 2).reshape(b, c, hh, ww)
        return (x + a) * _RESIDUAL_SCALE


class Level(nn.Module):
    """One U-Net level: [conv + FIR down] -> res blocks -> [attention] -> [FIR up + conv]."""

    def __init__(self, cin, cout, blocks, temb, mcfg, down=False, up=False, attention=False):
        super().__init__()
        g, eps, circ = mcfg.num_groups, mcfg.gn_eps, mcfg.circular_padding
        self.circ, self.down, self.up = circ, down, up
        if down:
            self.down_conv = Conv(cin, cout, 3, circ)
            cin = cout
        for i in range(blocks):
            self.add_module(f"res_{i}", ResBlock(cin if i == 0 else cout, cout, temb, g, eps, circ))
        self.blocks = blocks
        self.attn = SelfAttention(cout, mcfg.num_heads, g, eps) if attention else None
        if up:
            self.up_conv = Conv(cout, cout, 3, circ)

    def forward(self, h, temb_act):
        if self.down:
            h = _fir_down(self.down_conv(h), self.circ)
        for i in range(self.blocks):
            h = getattr(self, f"res_{i}")(h, temb_act)
        if self.attn is not None:
            h = self.attn(h)
        if self.up:
            h = self.up_conv(_fir_up(h, self.circ))
        return h


class TwinUNet(nn.Module):
    """The Efficient U-Net of `lidarup_jax.model.unet.EfficientUNet`, NCHW.

    Call: ``(x (B, D, H, W) float32, log_snr (B,)) -> eps (B, data_channels, H, W)`` float32 at
    the full image size (the Fourier features of the ray-angle table are a buffer); pass
    ``coord_term=model.coord_term()`` to reuse in_conv's coordinate part across calls, as our
    sampler does.
    """

    def __init__(self, config, coords: np.ndarray):
        super().__init__()
        mcfg, spec = config.model, config.image
        if mcfg.coord_encoding != "fourier":
            raise ValueError("TwinUNet: only coord_encoding='fourier' is implemented")
        self.mcfg = mcfg
        ch = [mcfg.base_channels] + [mcfg.base_channels * m for m in mcfg.channel_multipliers]
        temb = mcfg.time_embedding_channels
        self.time_mlp_in = nn.Linear(mcfg.base_channels, temb)
        self.time_mlp_out = nn.Linear(temb, temb)
        self.register_buffer("coord_feats", _fourier_features(coords, spec.height, spec.width))
        self.data_in = mcfg.input_channels
        self.in_conv = Conv(self.data_in + self.coord_feats.shape[1], ch[0], 3, mcfg.circular_padding)
        levels, blocks = mcfg.num_levels, mcfg.blocks_per_level
        for k in range(levels):
            self.add_module(f"down_{k}", Level(ch[k], ch[k + 1], blocks[k], temb, mcfg, down=k > 0,
                                               attention=mcfg.attention_levels[k]))
        for k in range(levels):
            cin = ch[k + 1] * (1 if k == levels - 1 else 2)
            self.add_module(f"up_{k}", Level(cin, ch[k], blocks[k], temb, mcfg, up=k > 0,
                                             attention=mcfg.attention_levels[k]))
        self.out_conv = Conv(ch[0], mcfg.data_channels, 3, mcfg.circular_padding)

    def coord_term(self) -> torch.Tensor:
        """in_conv of the coordinate features plus its bias: (1, C_0, H, W)."""
        w = self.in_conv.weight[:, self.data_in :]
        return F.conv2d(_circular_w(self.coord_feats, 1) if self.in_conv.circ else self.coord_feats, w,
                        self.in_conv.bias, padding=self.in_conv.padding)

    def forward(self, x: torch.Tensor, log_snr: torch.Tensor, coord_term: torch.Tensor | None = None):
        temb = self.time_mlp_out(F.silu(self.time_mlp_in(_timestep_embedding(log_snr, self.mcfg.base_channels))))
        temb_act = F.silu(temb)
        if coord_term is None:
            coord_term = self.coord_term()
        w = self.in_conv.weight[:, : self.data_in]
        h = F.conv2d(_circular_w(x, 1) if self.in_conv.circ else x, w, None, padding=self.in_conv.padding) + coord_term
        levels = self.mcfg.num_levels
        skips = []
        for k in range(levels):
            h = getattr(self, f"down_{k}")(h, temb_act)
            skips.append(h)
        for k in reversed(range(levels)):
            if k < levels - 1:
                h = torch.cat([h, skips[k]], dim=1)
            h = getattr(self, f"up_{k}")(h, temb_act)
        return self.out_conv(h).float()


# ----------------------------------------------------------------------------- weights
def _flat(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flat(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def state_dict_from_weights(weights) -> dict:
    """Our nested weight dict (Flax layout) -> a `TwinUNet` state dict (float32 tensors)."""
    out = {}
    for names, value in _flat(weights):
        arr = np.array(value, np.float32)  # a writable copy
        leaf = names[-1]
        if leaf == "kernel":
            arr = arr.transpose(3, 2, 0, 1) if arr.ndim == 4 else arr.T
        out[".".join(names[:-1]) + "." + ("bias" if leaf == "bias" else "weight")] = torch.from_numpy(np.ascontiguousarray(arr))
    return out


def twin_from_params(params) -> TwinUNet:
    """A `TwinUNet` (float32, eval mode, CPU) holding the weights and ray-angle table of ``params``.

    Raises ValueError when the model has a layout the twin does not cover.
    """
    model = TwinUNet(params.config, np.asarray(params.coords))
    sd = state_dict_from_weights(params.weights)
    sd["coord_feats"] = model.coord_feats
    missing, unexpected = model.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise ValueError(f"twin_from_params: weights do not fit the twin (missing {missing[:4]}, unexpected {unexpected[:4]})")
    return model.eval()


def randomized_weights(params, seed: int = 0):
    """``params`` with every weight redrawn at random (the zero-initialised layers too, GroupNorm
    affines near 1 / 0), so that a parity check exercises every layer. Returns new ModelParams."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)

    def draw(path, v):
        names = [str(getattr(p, "key", p)) for p in path]
        shape = np.shape(v)
        if names[-2].startswith("norm"):
            return (float(names[-1] == "scale") + 0.1 * rng.standard_normal(shape)).astype(np.float32)
        if names[-1] == "bias":
            return jnp.asarray(rng.uniform(-0.1, 0.1, shape).astype(np.float32))
        return jnp.asarray((rng.uniform(-1, 1, shape) / math.sqrt(int(np.prod(shape[:-1])))).astype(np.float32))

    return params.replace(weights=jax.tree_util.tree_map_with_path(draw, params.weights))


# ----------------------------------------------------------------------------- sampler
def _schedule(steps: int, dcfg) -> np.ndarray:
    """(steps + 1,) log-SNR grid, in float32 as our `diffusion.schedule` computes it."""
    t = np.linspace(1.0, 0.0, steps + 1, dtype=np.float32)
    arg = np.float32(dcfg.t_min) + t * np.float32(dcfg.t_max - dcfg.t_min)
    return (np.float32(-2.0) * np.log(np.tan(arg))).astype(np.float64)


def _alpha_sigma(lam: float):
    return math.sqrt(1.0 / (1.0 + math.exp(-lam))), math.sqrt(1.0 / (1.0 + math.exp(lam)))


@torch.no_grad()
def twin_sample_inpaint(model: TwinUNet, x_known, mask, *, steps: int, diffusion, noises=None, generator=None,
                        memory_format=torch.contiguous_format):
    """The conditional sampler of `lidarup_jax.diffusion.sampling.sample_inpaint` in torch.

    Args:
      model: a `TwinUNet` (plain model only: ``prior='none'``).
      x_known: (B, C, H, W) float32 known image; mask: (B, H, W), 1 = generate.
      steps: reverse steps; diffusion: our `DiffusionConfig` (sampler, prediction, clipping).
      noises: optional (steps + 1, B, C, H, W) standard-normal draws (our ``noises=`` order);
        otherwise drawn with ``generator``.
    Returns:
      (B, C, H, W) float32; pixels with mask = 0 equal x_known.
    """
    if model.mcfg.prior != "none":
        raise ValueError("twin_sample_inpaint: only models with prior='none' are covered")
    lam = _schedule(steps, diffusion)
    gen = (mask[:, None] > 0.5).expand_as(x_known)
    draw = (lambda i: noises[i]) if noises is not None else (lambda i: torch.randn(
        x_known.shape, generator=generator, device=x_known.device).contiguous(memory_format=memory_format))
    x = torch.where(gen, draw(0), x_known)
    term = model.coord_term()
    batch = x.shape[0]
    for i in range(steps):
        (a_t, s_t), (a_s, s_s) = _alpha_sigma(lam[i]), _alpha_sigma(lam[i + 1])
        out = model(x, x.new_full((batch,), float(lam[i])), term)
        eps = out if diffusion.prediction == "eps" else s_t * x + a_t * out
        x0 = (x - s_t * eps) / a_t
        if diffusion.clip_x0:
            x0 = x0.clamp(-1.0, 1.0)
        if diffusion.sampler == "ancestral":
            c = -math.expm1(lam[i] - lam[i + 1])
            x = a_s * (x * ((1.0 - c) / a_t) + c * x0) + (s_s * math.sqrt(c)) * draw(i + 1)
        else:
            x = a_s * x0 + s_s * ((x - a_t * x0) / s_t)
        x = torch.where(gen, x, x_known)
    if diffusion.clamp_output:
        x = torch.where(gen, x.clamp(-1.0, 1.0), x_known)
    return x


# ----------------------------------------------------------------------------- training step
class TwinTrainer:
    """One training step of the twin, as `lidarup_jax.diffusion.training.train_step` does it for a
    plain epsilon model: q(x0, t, eps) on the masked pixels, the masked min-SNR epsilon loss
    ("batch_mean"), backward, global-norm clipping, AdamW, EMA lerp (plain ``prior='none'``,
    ``prediction='eps'`` configs; the learning-rate schedule is left out)."""

    def __init__(self, model: TwinUNet, config, seed: int = 0, memory_format=torch.contiguous_format):
        if config.model.prior != "none" or config.diffusion.prediction != "eps":
            raise ValueError("TwinTrainer: only prior='none', prediction='eps' configs are covered")
        tc = config.train
        self.model, self.config = model.train(), config
        self.opt = torch.optim.AdamW(model.parameters(), lr=tc.learning_rate, betas=(tc.adam_b1, tc.adam_b2),
                                     eps=tc.adam_eps, weight_decay=tc.weight_decay)
        self.ema = [p.detach().clone() for p in model.parameters()]
        self.device = next(model.parameters()).device
        self.gen = torch.Generator(device=self.device).manual_seed(seed)
        self.memory_format = memory_format

    def step(self, images: torch.Tensor, mask: torch.Tensor) -> float:
        """images (B, C, H, W) float32, mask (B, H, W) 1 = generate -> the loss (a 0-d tensor)."""
        dcfg, tc = self.config.diffusion, self.config.train
        b = images.shape[0]
        t = torch.rand(b, generator=self.gen, device=self.device)
        lam = -2.0 * torch.log(torch.tan(dcfg.t_min + t * (dcfg.t_max - dcfg.t_min)))
        alpha, sigma = torch.sigmoid(lam).sqrt()[:, None, None, None], torch.sigmoid(-lam).sqrt()[:, None, None, None]
        noise = torch.randn(images.shape, generator=self.gen, device=self.device).contiguous(memory_format=self.memory_format)
        m = mask[:, None]
        x_t = torch.where(m > 0.5, alpha * images + sigma * noise, images)
        out = self.model(x_t, lam)
        per_sample = ((out - noise).square().sum(1) * mask).sum((1, 2)) / (mask.sum((1, 2)) + 1e-8)
        weight = torch.clamp(dcfg.min_snr_gamma * torch.exp(-lam), max=1.0) if dcfg.min_snr_gamma else torch.ones_like(lam)
        loss = per_sample.mean() * weight.mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if tc.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), tc.grad_clip_norm)
        self.opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.ema, [p.detach() for p in self.model.parameters()], 1.0 - tc.ema_decay)
        return loss.detach()

