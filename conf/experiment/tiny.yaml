# @package _global_
# A seconds-long smoke run: 5x5 retina of 6px RFs. Pair it with env=squares_small
# (128px squares) or env=noise:  python -m sensorimotor_jax +experiment=tiny env=squares_small
retina:
  grid: 5
  rf_size: 6
  decimation: [1, 2, 3]
  n_states: [8, 6, 4]
exploration:
  n_environments: 2
  n_saccades: 8000
  chunk_size: 2000
kmeans:
  n_samples: 2000
search:
  n_trials: 200
