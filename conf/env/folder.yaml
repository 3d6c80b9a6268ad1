# The images of a folder (PNG, JPEG, TIFF, PGM), each one environment in sorted file order,
# explored whole at its own size (colour -> gray by the BT.601 luma, 16-bit -> 8 bits):
#   python -m sensorimotor_jax env=folder env.path=DIR [env.search_path=DIR2]
name: folder
path: ???           # the folder explored (required)
search_path: null   # a folder of images for the visual search; null: the explored images
n_environments: null  # null: every image; exploration.n_environments=k takes a seeded sample of k
generator:
  _target_: sensorimotor_jax.image_worlds.image_folder
  path: ${..path}
  search_path: ${..search_path}
  name: ${..name}
