"""Deprecated import paths, kept working after the package was grouped into layers.

Before the layout of `ARCHITECTURE.md`, every module sat directly under `lidarup_jax`
(``lidarup_jax.sampling``, ``lidarup_jax.projection``, ...). `MOVED` maps each old dotted name
to its new home; `install()` puts a finder at the front of ``sys.meta_path`` that answers an
old name (and any submodule below it) with the new module object itself, so
``lidarup_jax.sampling is lidarup_jax.diffusion.sampling`` and monkeypatching either name patches
both. Each old name warns once with a `DeprecationWarning` naming the new path.

``lidarup_jax.model`` and ``lidarup_jax.diffusion`` are new packages with the old module names;
their ``__init__`` forwards the old attributes (``lidarup_jax.model.init_params``) instead.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings

MOVED: dict[str, str] = {
    "lidarup_jax.projection": "lidarup_jax.geometry.projection",
    "lidarup_jax.sensors": "lidarup_jax.geometry.sensors",
    "lidarup_jax.config": "lidarup_jax.model.config",
    "lidarup_jax.unet": "lidarup_jax.model.unet",
    "lidarup_jax.params": "lidarup_jax.model.params",
    "lidarup_jax.checkpoint": "lidarup_jax.model.checkpoint",
    "lidarup_jax.masks": "lidarup_jax.diffusion.masks",
    "lidarup_jax.prior": "lidarup_jax.diffusion.prior",
    "lidarup_jax.sampling": "lidarup_jax.diffusion.sampling",
    "lidarup_jax.training": "lidarup_jax.diffusion.training",
    "lidarup_jax.fit": "lidarup_jax.fitting.fit",
    "lidarup_jax.parallel": "lidarup_jax.fitting.parallel",
    "lidarup_jax.metrics_log": "lidarup_jax.fitting.metrics_log",
    "lidarup_jax.fileio": "lidarup_jax.io.fileio",
    "lidarup_jax.captures": "lidarup_jax.io.captures",
    "lidarup_jax.recordings": "lidarup_jax.io.recordings",
    "lidarup_jax.rerun_view": "lidarup_jax.io.rerun_view",
    "lidarup_jax.r2dm_import": "lidarup_jax.r2dm",
    "lidarup_jax.cli": "lidarup_jax.apps.cli",
    "lidarup_jax.metrics": "lidarup_jax.evaluation.metrics",
    "lidarup_jax.baselines": "lidarup_jax.evaluation.baselines",
    "lidarup_jax.error_analysis": "lidarup_jax.evaluation.error_analysis",
    "lidarup_jax.viz": "lidarup_jax.evaluation.viz",
}


def new_name(old: str) -> str | None:
    """The current dotted name for a deprecated one (or a submodule of it); None if not moved."""
    for prefix, target in MOVED.items():
        if old == prefix or old.startswith(prefix + "."):
            return target + old[len(prefix):]
    return None


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        return importlib.import_module(self.target)

    def exec_module(self, module):
        return None


class _MovedFinder(importlib.abc.MetaPathFinder):
    """Answers a deprecated module name with the module at its new path."""

    def find_spec(self, fullname, path=None, target=None):
        new = new_name(fullname)
        if new is None:
            return None
        warnings.warn(f"{fullname} is deprecated; import {new}", DeprecationWarning, stacklevel=3)
        spec = importlib.machinery.ModuleSpec(fullname, _AliasLoader(new))
        return spec


_FINDER = _MovedFinder()


def install() -> None:
    """Put the alias finder first on ``sys.meta_path`` (idempotent)."""
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)


def forward(module_name: str, target: str, name: str):
    """The attribute `name` of module `target`, warning that `module_name.name` moved there."""
    value = getattr(importlib.import_module(target), name)
    warnings.warn(f"{module_name}.{name} is deprecated; use {target}.{name}", DeprecationWarning, stacklevel=3)
    return value
