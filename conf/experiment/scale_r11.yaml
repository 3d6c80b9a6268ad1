# @package _global_
# 11x11 retina on 512px squares environments (the squares' count
# scales with the area), large enough for saccades=all:
#   python -m sensorimotor_jax +experiment=scale_r11 saccades=all
defaults:
  - override /retina: r11
env:
  generator:
    size: 512
