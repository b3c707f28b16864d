"""The pre-layout module paths keep working: same module objects, with a deprecation warning."""

import importlib
import sys
import warnings

import pytest

from lidarup_jax import _compat


@pytest.mark.parametrize("old", sorted(_compat.MOVED))
def test_old_module_path_is_the_new_module(old):
    new = importlib.import_module(_compat.MOVED[old])
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=_compat.MOVED[old].replace(".", r"\.")):
        alias = importlib.import_module(old)
    assert alias is new


def test_submodule_of_a_moved_package_is_not_loaded_twice():
    import lidarup_jax.io.recordings.kinds as kinds

    sys.modules.pop("lidarup_jax.recordings.kinds", None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from lidarup_jax.recordings import kinds as old_kinds
    assert old_kinds is kinds


def test_monkeypatching_the_old_name_patches_the_new_module(monkeypatch):
    from lidarup_jax.diffusion import sampling

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        old = importlib.import_module("lidarup_jax.sampling")
    monkeypatch.setattr(old, "DEFAULT_KEY_SEED", 123)
    assert sampling.DEFAULT_KEY_SEED == 123


@pytest.mark.parametrize("package, name, home", [
    ("lidarup_jax.model", "init_params", "lidarup_jax.model.denoiser"),
    ("lidarup_jax.diffusion", "alpha_sigma", "lidarup_jax.diffusion.schedule"),
])
def test_old_module_attributes_forward_from_the_new_package(package, name, home):
    pkg = importlib.import_module(package)
    with pytest.warns(DeprecationWarning, match=name):
        value = getattr(pkg, name)
    assert value is getattr(importlib.import_module(home), name)


def test_unknown_names_still_fail():
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("lidarup_jax.no_such_module")
    with pytest.raises(AttributeError):
        importlib.import_module("lidarup_jax.model").no_such_name
    assert _compat.new_name("lidarup_jax.cloud") is None
    assert _compat.new_name("lidarup_jax.recordings.kinds") == "lidarup_jax.io.recordings.kinds"
