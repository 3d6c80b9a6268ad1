"""Compiled host kernels used behind the public JAX API."""
