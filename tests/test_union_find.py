"""The one union-find (union_find.components) and its two users, against a breadth-first search."""

from collections import deque

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sensorimotor_jax import map_structure
from sensorimotor_jax.features import connected_components
from sensorimotor_jax.union_find import components


def bfs_components(n, edges) -> list[list[int]]:
    """The components of an undirected graph, each a sorted node list, by breadth-first search."""
    nbrs = [[] for _ in range(n)]
    for u, v in edges:
        nbrs[u].append(v)
        nbrs[v].append(u)
    seen, out = [False] * n, []
    for start in range(n):
        if seen[start]:
            continue
        seen[start], queue, comp = True, deque([start]), []
        while queue:
            x = queue.popleft()
            comp.append(x)
            for y in nbrs[x]:
                if not seen[y]:
                    seen[y] = True
                    queue.append(y)
        out.append(sorted(comp))
    return out


graphs = st.integers(1, 40).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=60)))


@settings(max_examples=60, deadline=None)
@given(graphs)
def test_components_root_every_node_at_its_components_smallest_node(graph):
    n, edges = graph
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    want = np.empty(n, np.int64)
    for comp in bfs_components(n, edges):
        want[comp] = comp[0]
    got = components(n, e[:, 0], e[:, 1])
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    # features numbers the components 0.. in order of their smallest node
    np.testing.assert_array_equal(connected_components(n, e), np.unique(want, return_inverse=True)[1])


@settings(max_examples=60, deadline=None)
@given(graphs)
def test_largest_component_is_the_largest_touched_component_ties_to_the_smallest_node(graph):
    n, edges = graph
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    want = np.zeros(n, bool)
    if edges:
        touched = {x for edge in edges for x in edge}
        comps = [c for c in bfs_components(n, edges) if c[0] in touched]
        size = max(len(c) for c in comps)
        want[min((c for c in comps if len(c) == size), key=lambda c: c[0])] = True
    np.testing.assert_array_equal(map_structure._largest_component(e[:, 0], e[:, 1], n), want)


def test_a_tie_goes_to_the_component_of_the_smallest_node():
    # {0, 5} and {1, 2}: union toward the second node (the old union-find) rooted them at 5 and 1 and took {1, 2}.
    np.testing.assert_array_equal(map_structure._largest_component(np.array([0, 2]), np.array([5, 1]), 6),
                                  [1, 0, 0, 0, 0, 1])
