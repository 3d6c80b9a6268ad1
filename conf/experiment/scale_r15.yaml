# @package _global_
# 15x15 retina on 640px squares environments (the squares' count
# scales with the area), large enough for saccades=all:
#   python -m sensorimotor_jax +experiment=scale_r15 saccades=all
defaults:
  - override /retina: r15
env:
  generator:
    size: 640
