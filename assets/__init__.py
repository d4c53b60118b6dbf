"""The MJCF model (quadrotor.xml), shipped in the wheel as the package reforma_jax.assets."""
