"""Test helpers shared across test modules (importable: pytest puts tests/ on sys.path)."""

import dataclasses
from pathlib import Path

from lidarup_jax.model.config import Config, ImageSpec, ModelConfig, TrainConfig, load_config

FIXTURES = Path(__file__).parent / "fixtures"


def micro_config(name: str = "c", **train_overrides) -> Config:
    """A paper config shrunk to 16x64 pixels, base 8, two levels (attention at the lowest)."""
    base = load_config(name)
    train = dataclasses.replace(
        TrainConfig(batch_size=4, learning_rate=2e-3, warmup_steps=5, total_steps=200, ema_start=5, ema_every=1, ema_decay=0.9),
        **train_overrides,
    )
    return dataclasses.replace(
        base,
        name=f"micro-{name}",
        image=ImageSpec(height=16, width=64),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, True), num_groups=4, num_heads=2),
        train=train,
    )


def micro_cli_params(name: str = "micro-cli", height: int = 64, attention: bool = True):
    """A 64x64 micro model (64 rows: HDL-64E thinned, HDL-32E x2 or VLP-16 x4) for the command-line
    and point-cloud tests, with the zero-initialised output layers given weights so that samples
    depend on the noise."""
    import jax

    from lidarup_jax.model.denoiser import init_params

    config = dataclasses.replace(
        load_config("c"),
        name=name,
        image=ImageSpec(height=height, width=64),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1,
                          attention_levels=(False, attention), num_groups=4, num_heads=2),
    )
    params = init_params(config, jax.random.key(0))
    return params.replace(weights=jax.tree_util.tree_map(
        lambda w: w + 0.01 * jax.numpy.cos(jax.numpy.arange(w.size).reshape(w.shape)), params.weights))


def write_synthetic_split(root: Path, parts=("train", "train", "val")) -> Path:
    """Generated scans ``root/scans/s{i}.bin`` (KITTI .bin, `synthetic_scan(i)`), one scene each,
    and a split file ``root/split.tsv`` naming scan i's part ``parts[i]`` with its SHA-256 and
    point count, as `lidarup_jax.data.splits` reads it. Returns the split file's path."""
    import hashlib

    import numpy as np

    from lidarup_jax.data import splits, synthetic_scan

    (root / "scans").mkdir(parents=True, exist_ok=True)
    lines = ["\t".join(splits.COLUMNS)]
    for i, part in enumerate(parts):
        data = synthetic_scan(i).astype(np.float32).tobytes()
        (root / "scans" / f"s{i}.bin").write_bytes(data)
        sha = hashlib.sha256(data).hexdigest()
        lines.append("\t".join([f"scans/s{i}.bin", part, f"scene{i}", "0", sha, str(len(data) // 16), "test", "generated"]))
    split = root / "split.tsv"
    split.write_text("\n".join(lines) + "\n")
    return split
