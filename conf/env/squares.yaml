# White squares on black. The paper leaves size, count and side range open; these
# defaults give diverse views (about 10% uniform) and >= 95% search success.
name: squares
generator:
  _target_: sensorimotor_jax.environment.squares_environment
  _partial_: true
  size: 256
  n_squares: ${area_scaled:24,${.size}}  # 24 per 256x256 px, scaled with the area
  min_side: 6
  max_side: 36
