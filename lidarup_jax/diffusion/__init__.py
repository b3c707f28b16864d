"""The diffusion layer: the continuous-time schedule (`schedule`), training and inference masks
(`masks`), the interpolation prior (`prior`), the reverse samplers (`sampling`) and the loss and
train step (`training`)."""
