# @package _global_
# How environment complexity (square count x side range) moves search success and the
# environment-induced MI. Run with experiments/complexity_sweep.py, or:
#   python -m sensorimotor_jax -m +experiment=complexity_sweep
#   python experiments/aggregate.py multirun/complexity --x env.generator.n_squares --group env.generator.max_side
defaults:
  - override /env: squares

exploration:
  n_saccades: 20000
hydra:
  sweep:
    dir: multirun/complexity
  sweeper:
    params:
      env.generator.n_squares: 8,24,48,96
      env.generator.max_side: 16,36,64
