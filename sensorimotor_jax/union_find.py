"""Connected components of an undirected graph by union-find: the one implementation, used by
:func:`~sensorimotor_jax.features.connected_components` and the structure map."""

from __future__ import annotations

import numpy as np

__all__ = ["components"]


def components(n_nodes: int, u, v) -> np.ndarray:
    """(n_nodes,) int64 root of each node: the smallest node of its component.

    Args:
      n_nodes: number of nodes.
      u, v: (E,) int node indices in [0, n_nodes), edge k joining u[k] and v[k] (self-loops
        and repeats are allowed; not checked here: the callers check their own input).
    """
    parent = np.arange(int(n_nodes))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]  # path halving
            x = parent[x]
        return x

    for a, b in zip(np.asarray(u).tolist(), np.asarray(v).tolist()):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)  # each root is its component's smallest node
    return np.array([find(x) for x in range(int(n_nodes))], np.int64)
