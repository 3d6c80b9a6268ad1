# scikit-image's three texture photographs (offline; needs pip install -e ".[images]"),
# each one environment, explored whole at its own size.
name: textures
n_environments: null  # null: all three
generator:
  _target_: sensorimotor_jax.image_worlds.skimage_world
  names: [brick, grass, gravel]
  name: ${..name}
