"""`EvalSettings`: what to evaluate and how, frozen and validated when made."""

from __future__ import annotations

import dataclasses
from typing import Optional

from lidarup_jax.checks import positive_int
from lidarup_jax.evaluation.baselines import DOMAINS
from lidarup_jax.evaluation.methods import REGISTRY

__all__ = ["EvalSettings", "SYNTHETIC_SEED_OFFSET"]

SYNTHETIC_SEED_OFFSET = 1000  # --synthetic uses SyntheticSource(seed=1000 + seed); training uses 1 + seed


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """What to evaluate and how (static, hashable).

    Attributes:
      ratio: row upsampling factor r (sparse = rows 0, r, 2r, …).
      methods: names in `methods.REGISTRY`, in table order.
      steps: sampling step counts for ``ours`` (one result entry each).
      seed: base seed of every sampling key (`lidarup_jax.evaluation.keys`).
      batch_size: scans per sampler call (results do not depend on it).
      samples: K samples per scan for the uncertainty entries (1: none).
      filter_std: relative depth-std threshold for the filtered entry (needs samples >= 2).
      repaint_steps, resamples, jump: RePaint schedule of ``r2dm``.
      interpolation_domain: `baselines.DOMAINS` entry for the interpolation baselines.
      point_metrics: compute the point-set metrics (KD-trees; ~0.2 s per scan and entry at 64×1024).
      voxel_size, fscore_tau: metres.
      max_scans: evaluate at most this many scans (the first ones).
      example_scans: keep the images of this many first scans for figures.
      workers: threads for the nearest-neighbour queries (−1: all cores).
      keep_reading: also score ``ours`` read without drops (entries ``"ours@N/keep"``): for a
        model with a validity channel, every generated surface kept (what the ``masked``
        protocol rewards; `lidarup_jax.diffusion.validity`); for other models the same image.
    """

    ratio: int = 4
    methods: tuple[str, ...] = ("nearest", "bilinear", "bicubic", "ours")
    steps: tuple[int, ...] = (1, 2, 4, 8)
    seed: int = 0
    batch_size: int = 4
    samples: int = 1
    filter_std: Optional[float] = None
    repaint_steps: int = 32
    resamples: int = 10
    jump: int = 1
    interpolation_domain: str = "normalized"
    point_metrics: bool = True
    voxel_size: float = 0.1
    fscore_tau: float = 0.1
    max_scans: Optional[int] = None
    example_scans: int = 3
    workers: int = 1
    keep_reading: bool = False

    def __post_init__(self):
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "steps", tuple(dict.fromkeys(int(s) for s in self.steps)))
        _check_methods(self)
        for name in ("ratio", "batch_size", "samples", "repaint_steps", "resamples", "jump"):
            positive_int(getattr(self, name), name, where="EvalSettings")
        for s in self.steps:
            positive_int(s, "each of steps", where="EvalSettings")
        if self.max_scans is not None:
            positive_int(self.max_scans, "max_scans", where="EvalSettings")
        _check_options(self)


def _check_methods(s: EvalSettings) -> None:
    unknown = [m for m in s.methods if m not in REGISTRY]
    if unknown:
        raise ValueError(f"EvalSettings: unknown method(s) {unknown}; known: {', '.join(REGISTRY)}")
    if not s.methods:
        raise ValueError("EvalSettings: no methods to evaluate")
    if len(set(s.methods)) != len(s.methods):
        raise ValueError(f"EvalSettings: methods listed twice: {s.methods}")
    if "ours" in s.methods and not s.steps:
        raise ValueError("EvalSettings: method 'ours' needs at least one step count")


def _check_options(s: EvalSettings) -> None:
    if s.filter_std is not None:
        if not s.filter_std > 0:
            raise ValueError(f"EvalSettings: filter_std must be positive, got {s.filter_std}")
        if s.samples < 2:
            raise ValueError("EvalSettings: filter_std needs samples >= 2 (the spread of one sample is 0)")
    if s.interpolation_domain not in DOMAINS:
        raise ValueError(f"EvalSettings: unknown interpolation domain {s.interpolation_domain!r}; known: {DOMAINS}")
    if s.example_scans < 0:
        raise ValueError("EvalSettings: example_scans must be >= 0")
    if not (s.voxel_size > 0 and s.fscore_tau > 0):
        raise ValueError("EvalSettings: voxel_size and fscore_tau must be positive")
