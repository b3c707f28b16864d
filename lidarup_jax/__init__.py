"""lidarup-jax: fast LiDAR upsampling with conditional diffusion models."""
