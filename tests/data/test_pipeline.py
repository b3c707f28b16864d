"""The grain input pipeline: batches, augmentation, sharding, resume, bad items (skip and try_get)."""

from __future__ import annotations

import numpy as np
import pytest

from lidarup_jax.model.config import TrainConfig, load_config
from lidarup_jax.data.pipeline import (
    AugmentConfig,
    augment_example,
    augment_names,
    crop_azimuth,
    make_train_iterator,
)
from lidarup_jax.data.scan_source import ScanSource
from lidarup_jax.data.scans import BadScanError

H, W = 4, 16


def _coded_image(index: int) -> np.ndarray:
    """(H, W, 2) image whose every pixel encodes (index, row, col) uniquely."""
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    code = (index * H * W + rows * W + cols).astype(np.float32)
    return np.stack([code, -code], axis=-1)


def _decode(image: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """Inverse of _coded_image for an augmented image: (source index, rows, source columns)."""
    code = image[..., 0].astype(np.int64)
    index = code // (H * W)
    assert (index == index.flat[0]).all(), "pixels of one image come from several source images"
    rem = code % (H * W)
    return int(index.flat[0]), rem // W, rem % W


class CodedSource(ScanSource):
    """In-memory source of coded images; items in `bad` raise like a corrupt file."""

    def __init__(self, n: int, bad=(), **kw):
        super().__init__(**kw)
        self.n, self.bad = n, set(bad)

    def __len__(self):
        return self.n

    def describe(self, index):
        return f"scan_{index:04d}.bin"

    def load(self, index):
        if index in self.bad:
            raise BadScanError(self.describe(index), "non-finite", "3 of 100 points have NaN or inf values")
        return {"image": _coded_image(index), "label": _coded_image(index)[..., 0].astype(np.int32), "index": np.int64(index)}


def _take(it, k):
    return [next(it) for _ in range(k)]


def _train(src, **kw):
    args = dict(batch_size=4, seed=3, shard_index=0, shard_count=1, num_threads=1, prefetch=2)
    args.update(kw)
    return make_train_iterator(src, **args)


def test_train_batches_are_augmented_column_permutations_of_source_scans():
    it = _train(CodedSource(12), crop_width=8, keys=("image", "label"))
    batches = _take(it, 3)
    batch = batches[0]
    assert set(batch) == {"image", "label"}
    assert batch["image"].shape == (4, H, 8, 2) and batch["image"].dtype == np.float32
    assert batch["label"].shape == (4, H, 8)
    flipped, starts = [], set()
    for img, lab in zip(np.concatenate([b["image"] for b in batches]), np.concatenate([b["label"] for b in batches])):
        idx, rows, cols = _decode(img)
        np.testing.assert_array_equal(rows, np.arange(H)[:, None].repeat(8, 1))  # rows never move
        # Columns are consecutive modulo W, ascending (rolled) or descending (flipped).
        step = (cols[0, 1:] - cols[0, :-1]) % W
        assert (step == 1).all() or (step == W - 1).all()
        flipped.append(bool((step == W - 1).all()))
        starts.add(int(cols[0, 0]))
        assert (cols == cols[0]).all()
        np.testing.assert_array_equal(lab, img[..., 0].astype(np.int32))  # label moved with the image
        assert 0 <= idx < 12
    assert any(flipped) and not all(flipped), "flip should be random"
    assert len(starts) > 3, "roll should be random"


@pytest.mark.parametrize("name", ["c", "e", "r2dm"])
def test_paper_configs_leave_images_unchanged_except_for_the_crop(name):
    augment = load_config(name).train.augment
    assert augment == ()  # R2DM and the authors' code train without roll / flip
    whole = [x for b in _take(_train(CodedSource(8), augment=augment), 4) for x in b["image"]]
    for img in whole:
        np.testing.assert_array_equal(img, _coded_image(_decode(img)[0]))
    starts = set()
    for img in (x for b in _take(_train(CodedSource(8), augment=augment, crop_width=8), 6) for x in b["image"]):
        idx, rows, cols = _decode(img)
        assert ((cols[0, 1:] - cols[0, :-1]) % W == 1).all(), "a crop never mirrors"
        np.testing.assert_array_equal(img, crop_azimuth(_coded_image(idx), int(cols[0, 0]), 8))
        starts.add(int(cols[0, 0]))
    assert len(starts) > 3, "the crop start is still random"


def test_tiny_config_rolls_and_flips():
    augment = load_config("tiny").train.augment
    assert augment == ("roll", "flip")
    images = [x for b in _take(_train(CodedSource(8), augment=augment), 6) for x in b["image"]]
    changed, flipped = 0, 0
    for img in images:
        idx, _, cols = _decode(img)
        changed += not np.array_equal(img, _coded_image(idx))
        flipped += bool(((cols[0, 1:] - cols[0, :-1]) % W == W - 1).all())
    assert changed > 0.8 * len(images) and 0 < flipped < len(images)
    # each on its own: roll never mirrors, flip never shifts
    for img in (x for b in _take(_train(CodedSource(8), augment=("roll",)), 3) for x in b["image"]):
        assert ((np.diff(_decode(img)[2][0]) % W) == 1).all()
    for img in (x for b in _take(_train(CodedSource(8), augment="flip"), 3) for x in b["image"]):
        cols = _decode(img)[2][0]
        assert cols.tolist() in (list(range(W)), list(range(W))[::-1])


def test_augment_names_are_validated():
    assert augment_names(True) == ("roll", "flip") and augment_names(False) == () and augment_names(None) == ()
    assert augment_names("flip,roll") == ("roll", "flip") and augment_names("none") == () and augment_names(()) == ()
    with pytest.raises(ValueError, match="unknown augmentation.*'crop'"):
        augment_names(("roll", "crop"))
    with pytest.raises(ValueError, match="unknown augmentation"):
        _train(CodedSource(4), augment="rotate")
    with pytest.raises(ValueError, match="augment"):
        TrainConfig(augment=("roll", "crop"))
    with pytest.raises(ValueError, match="augment"):
        TrainConfig(augment="roll")  # a bare string is not a tuple of names


def test_one_epoch_is_a_permutation_and_epochs_differ():
    src = CodedSource(16)
    it = _train(src, augment=False)
    epoch1 = np.concatenate([b["image"] for b in _take(it, 4)])
    epoch2 = np.concatenate([b["image"] for b in _take(it, 4)])
    order1 = [_decode(x)[0] for x in epoch1]
    order2 = [_decode(x)[0] for x in epoch2]
    assert sorted(order1) == list(range(16)) and sorted(order2) == list(range(16))
    assert order1 != list(range(16)), "not shuffled"
    assert order1 != order2, "every epoch should be shuffled differently"
    np.testing.assert_array_equal(epoch1[0], _coded_image(order1[0]))  # augment=False leaves scans unchanged


def test_same_seed_same_stream_other_seed_other_stream():
    a = [b["image"] for b in _take(_train(CodedSource(10), seed=7), 5)]
    b = [b["image"] for b in _take(_train(CodedSource(10), seed=7), 5)]
    c = [b["image"] for b in _take(_train(CodedSource(10), seed=8), 5)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_shards_are_disjoint_and_together_equal_the_single_process_stream():
    src = CodedSource(24)
    single = _take(_train(src, batch_size=8, crop_width=12), 3)
    shards = [_take(_train(src, batch_size=4, crop_width=12, shard_index=p, shard_count=2), 3) for p in range(2)]
    for step in range(3):
        got0 = {x.tobytes() for x in shards[0][step]["image"]}
        got1 = {x.tobytes() for x in shards[1][step]["image"]}
        want = {x.tobytes() for x in single[step]["image"]}
        assert not got0 & got1
        assert got0 | got1 == want  # same augmented scans for any process count
        # and in the same order: process batches concatenated = the single-process batch
        joined = np.concatenate([shards[0][step]["image"], shards[1][step]["image"]])
        np.testing.assert_array_equal(joined, single[step]["image"])


def test_restored_state_replays_exactly_the_next_batches():
    src = CodedSource(10)
    it = _train(src, crop_width=8)
    _take(it, 3)
    state = it.get_state()
    expected = [b["image"] for b in _take(it, 4)]
    fresh = _train(src, crop_width=8)
    fresh.set_state(state)
    got = [b["image"] for b in _take(fresh, 4)]
    for e, g in zip(expected, got):
        np.testing.assert_array_equal(e, g)


def test_orbax_checkpoint_manager_saves_and_restores_the_iterator(tmp_path):
    grain = pytest.importorskip("grain")
    ocp = pytest.importorskip("orbax.checkpoint")
    src = CodedSource(10)
    it = _train(src)
    _take(it, 2)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        mngr.save(2, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it), meta=ocp.args.JsonSave({"step": 2})))
        mngr.wait_until_finished()
    expected = [b["image"] for b in _take(it, 3)]

    fresh = _train(src)
    with ocp.CheckpointManager(tmp_path / "ckpt") as mngr:
        restored = mngr.restore(
            mngr.latest_step(), args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh), meta=ocp.args.JsonRestore())
        )
    assert restored.meta == {"step": 2}
    got = [b["image"] for b in _take(fresh, 3)]
    for e, g in zip(expected, got):
        np.testing.assert_array_equal(e, g)


def test_raise_mode_stops_at_a_bad_item_naming_it():
    it = _train(CodedSource(6, bad={2}), augment=False, shuffle=False)
    with pytest.raises(BadScanError, match="scan_0002.bin"):
        _take(it, 2)


def test_skip_mode_substitutes_counts_and_never_serves_bad_items():
    src = CodedSource(12, bad={0, 5, 6}, on_error="skip")
    it = _train(src, augment=False, num_threads=2)
    seen = [_decode(x)[0] for b in _take(it, 9) for x in b["image"]]  # three epochs
    assert not {0, 5, 6} & set(seen)
    stats = it.skip_stats()
    assert stats.bad_items == 3 and stats.by_reason == {"non-finite": 3}
    assert stats.substitutions >= 9  # each bad item is substituted once per epoch
    assert any("scan_0005.bin" in m for m in stats.examples)
    # Deterministic substitution: the next good index.
    assert src[5]["index"] == 7 and src[0]["index"] == 1 and src[11]["index"] == 11


def test_skip_mode_try_get_drops_bad_items_instead_of_duplicating():
    """What the evaluation reads through: a bad item is None (counted once), never a substitute."""
    src = CodedSource(10, bad={3, 9}, on_error="skip")
    got = [src.try_get(i) for i in range(10)] + [src.try_get(3)]
    assert [i for i, el in enumerate(got[:10]) if el is not None] == [0, 1, 2, 4, 5, 6, 7, 8]
    assert got[10] is None and all(int(el["index"]) == i for i, el in enumerate(got[:10]) if el is not None)
    assert src.skip_stats().bad_items == 2 and src.skip_stats().substitutions == 0


def test_skip_mode_gives_up_when_most_items_are_bad():
    src = CodedSource(200, bad=set(range(200)) - {199}, on_error="skip")
    src.min_items_for_fraction = 10
    with pytest.raises(BadScanError, match="systematic"):
        src[0]


def test_augment_draws_do_not_depend_on_which_augmentations_are_enabled():
    ex = {"image": _coded_image(1)}
    full = augment_example(ex, np.random.default_rng(5), AugmentConfig(roll=True, flip=True, crop_width=None))
    roll_only = augment_example(ex, np.random.default_rng(5), AugmentConfig(roll=True, flip=False))
    _, _, c_full = _decode(full["image"])
    _, _, c_roll = _decode(roll_only["image"])
    # Same shift in both: either identical columns or the mirrored order of the same shift.
    assert np.array_equal(c_full, c_roll) or np.array_equal(c_full[:, ::-1], c_roll)


def test_crop_wraps_around_the_azimuth():
    cols = _decode(crop_azimuth(_coded_image(0), 14, 4))[2][0]
    assert cols.tolist() == [14, 15, 0, 1]
    with pytest.raises(ValueError, match="crop width"):
        crop_azimuth(_coded_image(0), 0, W + 1)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="batch_size"):
        _train(CodedSource(4), batch_size=0)
    with pytest.raises(ValueError, match="shard_index"):
        _train(CodedSource(4), shard_index=2, shard_count=2)
