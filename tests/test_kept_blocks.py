"""A streamed run keeps the blocks its readers declare (``BlockRequest``): the search, the
feature matches and the figures then read none from the store (Fig. 3's default blocks were
once left out: two store chunks read per figure)."""

import jax
import pytest

from sensorimotor_jax import features, plots, search
from sensorimotor_jax.pipeline import RunOptions, run
from sensorimotor_jax.retina import coupled_targets
from sensorimotor_jax.streaming import BlockRequest, StreamedCounts, slab_memory


class _CountingArray:
    """The store's array, counting the reads that reach it."""

    def __init__(self, array):
        self.array, self.reads = array, 0
        self.shape, self.dtype = array.shape, array.dtype

    def __getitem__(self, key):
        self.reads += 1
        return self.array[key]


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    from test_pipeline import tiny_config

    config = tiny_config(n_saccades=2000, chunk_size=1000, search_trials=50, n_fixations=300)
    options = RunOptions(counts_memory_gb=slab_memory(3, config.layout.total_states) / 2**30,
                         work_dir=str(tmp_path_factory.mktemp("work")))
    result = run(config, jax.random.key(2), options=options, progress_bar=False)
    assert isinstance(result.counts, StreamedCounts)
    return result


def _readers(result, counts, tmp_path):
    """Every reader of a run's counts, as the app calls them."""
    layout = result.config.layout
    features.feature_matches(counts, result.prototypes, result.sensor, layout, result.saccades)
    search.search_policy(result.mutual_information, counts, layout, result.saccades)
    plots.plot_fig3(result._replace(counts=counts), tmp_path / "fig3.png")
    plots.plot_fig4(result._replace(counts=counts), tmp_path / "fig4.png")


def _counting(counts: StreamedCounts, drop=()) -> StreamedCounts:
    kept = {k: counts.blocks[k] for k in counts.blocks.keys() if k not in drop}
    return StreamedCounts(_CountingArray(counts.array), counts.n_states, kept, record=counts.record)


def test_the_readers_read_only_kept_blocks(streamed, tmp_path):
    counts = _counting(streamed.counts)
    _readers(streamed, counts, tmp_path)
    assert counts.array.reads == 0


def test_a_block_not_kept_is_read_from_the_store(streamed, tmp_path):
    """The check above can fail: without one coupled block, the feature matches read the store."""
    layout = streamed.config.layout
    target = coupled_targets(layout, streamed.saccades)
    a = next(a for a in range(layout.n_rf) if target[0, a] >= 0 and target[0, a] != a)
    counts = _counting(streamed.counts, drop={(0, a, int(target[0, a]))})
    features.feature_matches(counts, streamed.prototypes, streamed.sensor, layout, streamed.saccades)
    assert counts.array.reads > 0


def test_the_requests_union():
    a = BlockRequest(frozenset({"target"}))
    b = BlockRequest(frozenset({"diagonal"}), (4,), frozenset({(0, 1, 2)}))
    assert (a | b) == BlockRequest(frozenset({"target", "diagonal"}), (4,), frozenset({(0, 1, 2)}))
    assert features.KEPT_BLOCKS.pairs == {"target"}
