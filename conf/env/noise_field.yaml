# White noise over a 65536 x 65536 image per environment, computed per pixel and never
# stored: the exploration draws positions over the whole image, so views rarely repeat
# (results.json: view_repeat_fraction_expected). K-means samples, fixations, the search and
# the figures use each image's top-left size x size corner.
name: noise_field
generator:
  _target_: sensorimotor_jax.environment.NoiseField
  size: 256
