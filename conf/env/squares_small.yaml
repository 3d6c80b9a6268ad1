# Squares scaled down for small retinas and quick runs (e.g. +experiment=tiny).
defaults:
  - squares
  - _self_
generator:
  size: 128
  n_squares: 32
  min_side: 2
  max_side: 10
