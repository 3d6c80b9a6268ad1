# The ten grayscale-convertible photographs scikit-image ships (offline, no download; needs
# pip install -e ".[images]"), each one environment, explored whole at its own size.
name: natural
n_environments: null  # null: all ten; exploration.n_environments=k takes a seeded sample of k
generator:
  _target_: sensorimotor_jax.image_worlds.skimage_world
  names: [astronaut, camera, cell, chelsea, clock, coffee, coins, hubble_deep_field, moon, rocket]
  name: ${..name}
