"""lidarup-jax: fast LiDAR upsampling with conditional diffusion models, in JAX/Flax.

Public API::

    import jax, lidarup_jax as lj
    config = lj.load_config("c")                   # the paper's configs "a".."j", "tiny", "r2dm"
    params = lj.init_params(config, jax.random.key(0))   # or lj.restore_params(path)
    dense = lj.upsample(params, sparse_img, steps=8)     # (B, H/r, W, 2) -> (B, H, W, 2)

Names are imported lazily so that `import lidarup_jax` stays cheap.
"""

from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "load_config": "lidarup_jax.model.config",
    "Config": "lidarup_jax.model.config",
    "CONFIG_NAMES": "lidarup_jax.model.config",
    "ModelParams": "lidarup_jax.model.params",
    "count_parameters": "lidarup_jax.model.params",
    "init_params": "lidarup_jax.model.denoiser",
    "denoise": "lidarup_jax.model.denoiser",
    "upsample": "lidarup_jax.diffusion.sampling",
    "inpaint": "lidarup_jax.diffusion.sampling",
    "repaint": "lidarup_jax.diffusion.sampling",
    "save_checkpoint": "lidarup_jax.model.checkpoint",
    "restore_params": "lidarup_jax.model.checkpoint",
    "CheckpointError": "lidarup_jax.model.checkpoint",
    "default_checkpoint_path": "lidarup_jax.model.checkpoint",
    "upsample_points": "lidarup_jax.cloud",
    "scan_to_image": "lidarup_jax.geometry.projection",
    "image_to_points": "lidarup_jax.geometry.projection",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'lidarup_jax' has no attribute {name!r}")


def __dir__():
    return __all__
