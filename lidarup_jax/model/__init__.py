"""The network layer: configs (`config`), the Efficient U-Net (`unet`), the weights pytree
(`params`), the denoiser built from them (`denoiser`) and checkpoints (`checkpoint`).

``lidarup_jax.model`` used to be the module now at `lidarup_jax.model.denoiser`; its names
(``lidarup_jax.model.init_params``, ``denoise``, ...) still resolve here, with a deprecation
warning.
"""

from lidarup_jax._compat import forward

_DENOISER = "lidarup_jax.model.denoiser"


def __getattr__(name):
    if name.startswith("__"):
        raise AttributeError(name)
    return forward(__name__, _DENOISER, name)
