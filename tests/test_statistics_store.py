"""The statistics store of a streamed run: round trip, and refusal of what does not belong."""

import numpy as np
import pytest

from sensorimotor_jax.counts_store import CountsStoreError
from sensorimotor_jax.statistics import BlockStatistics
from sensorimotor_jax.statistics_store import StatisticsStore, open_statistics_store


def _random_stats(rng, q, a):
    return BlockStatistics(**{name: (rng.integers(0, 9, (q, a, a)).astype(np.int32) if name == "dof"
                                     else rng.normal(size=(q, a, a)).astype(np.float32))
                              for name in BlockStatistics._fields})


def test_round_trip_slab_by_slab(tmp_path):
    rng = np.random.default_rng(0)
    whole = _random_stats(rng, 7, 4)
    store = StatisticsStore(tmp_path / "statistics.zarr", 7, 4, "abc")
    for q0, q1 in ((0, 3), (3, 6), (6, 7)):
        store.write(q0, BlockStatistics(*(f[q0:q1] for f in whole)))
    assert not (tmp_path / "statistics.zarr").exists()  # only once complete
    got = store.close("abc")
    for name, want in zip(BlockStatistics._fields, whole, strict=True):
        field = getattr(got, name)
        assert field.dtype == want.dtype
        np.testing.assert_array_equal(np.asarray(field), want)
        np.testing.assert_array_equal(np.asarray(field[2:5]), want[2:5])
    again = open_statistics_store(tmp_path / "statistics.zarr", counts_run_id="abc")
    np.testing.assert_array_equal(np.asarray(again.z), whole.z)
    assert [p.name for p in tmp_path.iterdir()] == ["statistics.zarr"]  # no temporary left


def test_incomplete_or_foreign_stores_are_refused(tmp_path):
    rng = np.random.default_rng(1)
    whole = _random_stats(rng, 3, 2)
    store = StatisticsStore(tmp_path / "s.zarr", 3, 2, "run-1")
    store.write(0, BlockStatistics(*(f[:2] for f in whole)))
    with pytest.raises(CountsStoreError, match="not every saccade"):
        store.close("run-1")
    store.discard()
    assert not list(tmp_path.iterdir())
    store = StatisticsStore(tmp_path / "s.zarr", 3, 2, "run-1")
    store.write(0, whole)
    store.close("run-1")
    with pytest.raises(CountsStoreError, match="another counts store"):
        open_statistics_store(tmp_path / "s.zarr", counts_run_id="run-2")
    with pytest.raises(CountsStoreError, match="not a statistics store"):
        open_statistics_store(tmp_path / "missing.zarr")


def test_a_format_1_store_is_refused_with_what_to_do(tmp_path):
    """Format 1 had an nmi field (the run's mi, computed a second time); this version writes format 2."""
    import zarr

    store = StatisticsStore(tmp_path / "s.zarr", 3, 2, "run-1")
    store.write(0, _random_stats(np.random.default_rng(2), 3, 2))
    store.close("run-1")
    group = zarr.open_group(str(tmp_path / "s.zarr"), mode="r+")
    assert "nmi" not in group
    group.create_array("nmi", shape=(3, 2, 2), dtype=np.float32, fill_value=0)
    group.attrs["sensorimotor_jax"] = {**group.attrs["sensorimotor_jax"], "format_version": 1}
    with pytest.raises(CountsStoreError, match="format 1.*older version.*run again"):
        open_statistics_store(tmp_path / "s.zarr", counts_run_id="run-1")
