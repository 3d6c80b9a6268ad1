# White noise: every pixel uniform in {0..255}.
name: noise
generator:
  _target_: sensorimotor_jax.environment.noise_environment
  _partial_: true
  size: 256
