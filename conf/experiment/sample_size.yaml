# @package _global_
# The sample-size curve: structure recovery under the three per-block detectors and the
# joint rule against the total number of saccades (10 environments x 1e3 ... 1e7 each =
# 1e4 ... 1e8), for squares and for fresh-view white noise (noise fields). Run with experiments/sample_size_curve.py, or:
#   python -m sensorimotor_jax -m +experiment=sample_size
# Its largest noise point is +experiment=noise_full.
exploration:
  n_environments: 10
run:
  figures: false
  checkpoint_every: 100
hydra:
  sweep:
    dir: multirun/sample_size
  sweeper:
    params:
      env: squares,noise_field
      exploration.n_saccades: 1000,10000,100000,1000000,10000000
