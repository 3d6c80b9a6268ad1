# @package _global_
# 9x9 retina on 384px squares environments (the squares' count
# scales with the area), large enough for saccades=all:
#   python -m sensorimotor_jax +experiment=scale_r9 saccades=all
defaults:
  - override /retina: r9
env:
  generator:
    size: 384
