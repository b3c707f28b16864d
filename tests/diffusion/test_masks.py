"""Mask families: shapes, statistics, determinism, jit/vmap; "code" and "text" styles."""

import dataclasses
import hashlib
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.diffusion import masks
from lidarup_jax.model.config import MaskConfig, load_config


def test_upsample_mask_keeps_every_kth_row():
    for k in (2, 4, 8):
        m = np.asarray(masks.upsample_mask(64, 16, k))
        kept = np.where(m[:, 0] == 0)[0]
        np.testing.assert_array_equal(kept, np.arange(0, 64, k))
        assert np.all(m == m[:, :1]), "upsampling masks whole rows"
    assert float(masks.upsample_mask(64, 16, 4).mean()) == 0.75  # 16 of 64 rows kept


def test_random_upsample_draws_all_factors():
    keys = jax.random.split(jax.random.key(0), 64)
    ms = jax.vmap(lambda k: masks.random_upsample_mask(k, 64, 8, (2, 4, 8)))(keys)
    fracs = set(np.round(np.asarray(ms.mean(axis=(1, 2))), 4).tolist())
    assert fracs == {0.5, 0.75, 0.875}


def test_simple_lines_statistics():
    keys = jax.random.split(jax.random.key(1), 400)
    ms = jax.vmap(lambda k: masks.simple_lines_mask(k, 64, 32, (0.1, 0.8)))(keys)
    ms = np.asarray(ms)
    assert np.all(ms == ms[:, :, :1]), "simple lines are whole rows"
    # E[p] = 0.45 for p ~ U(0.1, 0.8)
    assert abs(ms.mean() - 0.45) < 0.03
    per = ms.mean(axis=(1, 2))
    assert per.min() > 0.0 and per.max() < 1.0


def test_pepper_statistics():
    keys = jax.random.split(jax.random.key(2), 200)
    ms = np.asarray(jax.vmap(lambda k: masks.pepper_mask(k, 32, 32, (0.1, 0.8)))(keys))
    assert abs(ms.mean() - 0.45) < 0.03
    # not row-structured: rows within one mask differ
    assert np.mean([np.any(m != m[:, :1]) for m in ms]) > 0.99


def test_jitter_lines_are_connected_walks():
    keys = jax.random.split(jax.random.key(3), 100)
    ms = np.asarray(jax.vmap(lambda k: masks.jitter_lines_mask(k, 64, 256))(keys))  # "text" style
    frac = ms.mean()
    assert 0.1 < frac < 0.8
    # Lines drift: some masked row differs across columns (not straight rows).
    assert np.mean([np.any(m != m[:, :1]) for m in ms]) > 0.9
    # Every column of every mask has about the same number of masked pixels as its neighbours
    # (lines are continuous across columns): neighbouring columns differ by few pixels.
    diffs = np.abs(np.diff(ms, axis=2)).sum(axis=1)  # (B, W-1)
    assert np.median(diffs) <= 2
    # text style: lines run across the full width
    assert np.mean(ms.any(axis=1).all(axis=1)) > 0.9


def test_mask_values_are_binary_and_deterministic():
    cfg = load_config("f").masks
    f = jax.jit(masks.sample_masks, static_argnums=(1, 2, 3, 4))
    a = f(jax.random.key(7), cfg, 8, 64, 64)
    b = f(jax.random.key(7), cfg, 8, 64, 64)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(np.unique(np.asarray(a)).tolist()) <= {0.0, 1.0}
    assert a.shape == (8, 64, 64) and a.dtype == jnp.float32


def test_per_batch_mixing_uses_one_family():
    cfg = MaskConfig(families=("simple", "upsample"), upsample_factors=(4,), mixing="per_batch", style="text")
    for seed in range(6):
        ms = np.asarray(masks.sample_masks(jax.random.key(seed), cfg, 16, 64, 8))
        is_upsample = [np.array_equal(m, np.asarray(masks.upsample_mask(64, 8, 4))) for m in ms]
        assert all(is_upsample) or not any(is_upsample)


def test_unconditional_masks_everything():
    cfg = load_config("r2dm").masks
    assert float(masks.sample_masks(jax.random.key(0), cfg, 2, 8, 8).min()) == 1.0


def test_unknown_family_rejected():
    with pytest.raises(ValueError, match="unknown mask family"):
        MaskConfig(families=("stripes",))


# ------------------------------------------------------------------ "code" style (the authors' code)


def _walk_oracle(starts, draws, c0, c1, up, down, thick):
    """Plain-Python replay of the training code's jitter walk, fed the same uniforms."""
    width, _, height = draws.shape
    mask = np.zeros((height, width))
    for i in np.flatnonzero(starts):
        shift = count = 0
        for j in range(c0, c1):
            u = draws[j, :, i]
            if u[0] < 1 / (count + 1):
                count = count + 1 if count < 5 else 0
                if shift < 0:
                    shift = shift + 1 if u[1] > 10 * up / (math.log(abs(shift)) + 1) else shift - 1
                if shift > 0:
                    shift = shift - 1 if u[2] > 10 * down / (math.log(abs(shift)) + 1) else shift + 1
            if i + shift + thick < height and i + shift - thick >= 0:
                mask[i + shift - thick : i + shift + thick, j] = 1
            if shift == 0:
                shift += -1 if u[3] < 0.3 else (1 if u[3] > 0.7 else 0)
    return mask


_paint = jax.jit(masks._code_jitter_paint)  # one compile for every case below


@pytest.mark.parametrize("seed, thick, up", [(0, 1, 0.1), (1, 2, 0.2), (2, 1, 0.15)])
def test_code_jitter_walk_matches_a_plain_replay(seed, thick, up):
    rng = np.random.default_rng(seed)
    h, w = 24, 96
    starts = rng.random(h) < 0.3
    draws = rng.random((w, 4, h)).astype(np.float32)
    c0, c1 = 10, 80
    got = np.asarray(_paint(jnp.asarray(starts), jnp.asarray(draws), c0, c1, up, 0.12, thick))
    want = _walk_oracle(starts, draws.astype(np.float64), c0, c1, up, 0.12, thick)
    np.testing.assert_array_equal(got, want)
    assert want.sum() > 0


@pytest.fixture(scope="module")
def code_jitter():
    """300 code-style jitter masks of 32 x 128 (default parameters: t in {1, 2})."""
    keys = jax.random.split(jax.random.key(0), 300)
    return np.asarray(jax.jit(jax.vmap(lambda k: masks.code_jitter_lines_mask(k, 32, 128)))(keys))


def _vertical_runs(m):
    """Lengths of the vertical runs of masked pixels of one (H, W) mask."""
    padded = np.pad(m, ((1, 1), (0, 0)))
    edges = np.diff(padded, axis=0)
    starts = np.argwhere(edges.T > 0)
    ends = np.argwhere(edges.T < 0)
    return ends[:, 1] - starts[:, 1]


def test_code_jitter_lines_are_2t_rows_thick(code_jitter):
    thinnest, at_min = [], []
    for m in code_jitter:
        runs = _vertical_runs(m)
        if runs.size:
            thinnest.append(runs.min())
            at_min.append(np.mean(runs == runs.min()))
    assert np.median(at_min) > 0.5  # most runs are one line alone: 2t rows
    # t ~ U{1, 2} per sample paints 2 or 4 rows, never 1; a sample's thinnest run is 2t unless
    # its few lines overlap everywhere (a block of very few columns)
    thinnest = np.asarray(thinnest)
    assert thinnest.min() == 2 and np.mean(np.isin(thinnest, (2, 4))) > 0.9
    assert 0.3 < np.mean(thinnest == 2) < 0.7 and 0.25 < np.mean(thinnest == 4) < 0.7


def test_code_jitter_lines_span_only_part_of_the_rows_and_columns(code_jitter):
    ms = code_jitter
    h, w = ms.shape[1:]
    cols = ms.any(axis=1)  # (B, W)
    drawn = cols.any(axis=1)
    assert drawn.mean() > 0.7
    first = np.argmax(cols, axis=1)[drawn]
    last = (w - 1 - np.argmax(cols[:, ::-1], axis=1))[drawn]
    assert first.max() <= w // 2 and last.min() >= w // 2 - 1  # c0 <= W/2, c1 - 1 >= W/2 - 1
    assert last.max() <= w - 2  # c1 <= W - 1 is exclusive: the last column is never painted
    assert np.median(last - first + 1) < 0.8 * w and np.mean(first > w // 8) > 0.5
    rows = ms.any(axis=2)
    assert not rows[:, h - 1].any()  # a line's 2t rows must end before the last row
    # start rows lie in [r0, r1) with r0 <= H/2 and r1 <= H - 1: the top rows are masked less often
    per_row = ms.mean(axis=(0, 2))
    assert per_row[h // 2 - 2 : h // 2 + 2].mean() > 1.5 * per_row[:2].mean()


def test_code_style_never_draws_simple_when_families_are_mixed():
    for name, drawn in (("e", ("jitter", "pepper", "upsample")), ("g", ("pepper", "upsample")), ("h", ("jitter", "upsample"))):
        cfg = load_config(name).masks
        assert cfg.style == "code" and cfg.drawn_families == drawn
        assert dataclasses.replace(cfg, style="text").drawn_families == cfg.families
    cfg = dataclasses.replace(load_config("g").masks, mixing="per_sample")  # S+P+U -> P+U
    ms = np.asarray(jax.jit(masks.sample_masks, static_argnums=(1, 2, 3, 4))(jax.random.key(0), cfg, 64, 32, 64))
    whole_rows = np.all(ms == ms[:, :, :1], axis=(1, 2))
    up = np.asarray(masks.upsample_mask(32, 64, 4))
    is_up = np.array([np.array_equal(m, up) for m in ms])
    assert not np.any(whole_rows & ~is_up), "a simple-lines mask (whole random rows) was drawn"
    assert 10 < is_up.sum() < 54  # upsampling and pepper both occur
    # "simple" alone still works in code style
    alone = MaskConfig(families=("simple",))
    assert alone.drawn_families == ("simple",)
    ms = np.asarray(masks.sample_masks(jax.random.key(1), alone, 8, 32, 16))
    assert np.all(ms == ms[:, :, :1]) and 0 < ms.mean() < 1


def test_code_style_upsample_range_draws_every_integer_factor():
    cfg = load_config("a").masks  # the paper's 2-8x
    assert masks.upsample_factors_drawn(cfg) == (2, 3, 4, 5, 6, 7, 8)
    assert masks.upsample_factors_drawn(dataclasses.replace(cfg, style="text")) == (2, 4, 8)
    assert masks.upsample_factors_drawn(load_config("c").masks) == (4,)
    ms = np.asarray(masks.sample_masks(jax.random.key(0), cfg, 256, 64, 4))
    kept = [tuple(np.flatnonzero(m[:, 0] == 0)) for m in ms]
    factors = {k[1] - k[0] for k in kept}
    assert factors == set(range(2, 9))
    assert all(k == tuple(range(0, 64, k[1])) for k in kept)


# Digests of today's ("text" style) masks, recorded with jax 0.10.2 before the "code" style was
# added: the text style must keep drawing exactly the same masks.
_TEXT_DIGESTS = {
    "e/per_batch": "29679fd13d32469c",  # all four families, one per batch
    "f/per_sample": "23a5b36074d1c122",  # all four, per sample, k from (2, 4, 8)
    "h/per_sample": "59196cf87f5dbdc6",  # simple + jitter + upsample
}


@pytest.mark.parametrize("case", sorted(_TEXT_DIGESTS))
def test_text_style_masks_are_unchanged(case):
    name, mixing = case.split("/")
    cfg = dataclasses.replace(load_config(name).masks, style="text", mixing=mixing)
    f = jax.jit(masks.sample_masks, static_argnums=(1, 2, 3, 4))
    m = np.stack([np.asarray(f(jax.random.key(s), cfg, 4, 16, 64)) for s in range(6)])
    assert hashlib.sha256(np.packbits(m.astype(bool)).tobytes()).hexdigest()[:16] == _TEXT_DIGESTS[case]


def test_mask_style_is_validated():
    with pytest.raises(ValueError, match="style"):
        MaskConfig(style="paper")
    with pytest.raises(ValueError, match="jitter_thickness"):
        MaskConfig(jitter_thickness=(0, 2))
