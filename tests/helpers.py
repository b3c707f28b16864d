"""Test helpers shared across test modules (importable: pytest puts tests/ on sys.path)."""

import dataclasses
from pathlib import Path

from lidarup_jax.config import Config, ImageSpec, ModelConfig, TrainConfig, load_config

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
