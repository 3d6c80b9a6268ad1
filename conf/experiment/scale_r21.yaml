# @package _global_
# 21x21 retina on 896px squares environments (the squares' count scales with the
# area), large enough for saccades=all (Q = 440). Its (Q, S, S) table would take
# 32 GB as int32, so the run streams it (run.counts_memory_gb):
#   python -m sensorimotor_jax +experiment=scale_r21 saccades=all
defaults:
  - override /retina: r21
env:
  generator:
    size: 896
