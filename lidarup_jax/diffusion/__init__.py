"""The diffusion layer: the continuous-time schedule (`schedule`), training and inference masks
(`masks`), the interpolation prior (`prior`), the reverse samplers (`sampling`) and the loss and
train step (`training`).

``lidarup_jax.diffusion`` used to be the module now at `lidarup_jax.diffusion.schedule`; its
names (``lidarup_jax.diffusion.alpha_sigma``, ...) still resolve here, with a deprecation warning.
"""

from lidarup_jax._compat import forward

_SCHEDULE = "lidarup_jax.diffusion.schedule"


def __getattr__(name):
    if name.startswith("__"):
        raise AttributeError(name)
    return forward(__name__, _SCHEDULE, name)
