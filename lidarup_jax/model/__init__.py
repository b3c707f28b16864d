"""The network layer: configs (`config`), the Efficient U-Net (`unet`), the weights pytree
(`params`), the denoiser built from them (`denoiser`) and checkpoints (`checkpoint`)."""
