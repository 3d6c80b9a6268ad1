"""sensorimotor_jax: sensorimotor grounding of a scrambled, foveated visual field, in JAX."""

from sensorimotor_jax.counts import (
    BACKENDS,
    Counter,
    CountsState,
    counter,
    transition_counts,
)
from sensorimotor_jax.environment import make_environments, noise_environment, squares_environment
from sensorimotor_jax.exploration import explore, explore_chunk, quantise
from sensorimotor_jax.information import normalized_mutual_information, predictive_block, predictive_model
from sensorimotor_jax.kmeans import KMeansState, fit_prototypes, kmeans_fit, kmeans_init, kmeans_update
from sensorimotor_jax.map_continuity import continuity_map
from sensorimotor_jax.map_scores import procrustes_disparity
from sensorimotor_jax.map_structure import structure_map
from sensorimotor_jax.metrics import coupling_metrics, search_metrics, structure_metrics
from sensorimotor_jax.pipeline import ExperimentConfig, RunOptions, RunResult, run, warmup
from sensorimotor_jax.retina import RetinaLayout, coupled_targets, saccade_set
from sensorimotor_jax.search import SearchPolicy, SearchTrials, run_search, search_policy
from sensorimotor_jax.sensor import Readout, Sensor, decode_vector, init_sensor, readout_tables, sense, sense_views
from sensorimotor_jax.statistics import BlockStatistics, benjamini_yekutieli, block_statistics

__version__ = "0.1.0"

__all__ = [
    "BACKENDS",
    "BlockStatistics",
    "Counter",
    "CountsState",
    "ExperimentConfig",
    "KMeansState",
    "Readout",
    "RetinaLayout",
    "RunOptions",
    "RunResult",
    "SearchPolicy",
    "SearchTrials",
    "Sensor",
    "benjamini_yekutieli",
    "block_statistics",
    "counter",
    "coupled_targets",
    "continuity_map",
    "coupling_metrics",
    "decode_vector",
    "explore",
    "explore_chunk",
    "fit_prototypes",
    "init_sensor",
    "kmeans_fit",
    "kmeans_init",
    "kmeans_update",
    "make_environments",
    "noise_environment",
    "normalized_mutual_information",
    "predictive_block",
    "predictive_model",
    "procrustes_disparity",
    "quantise",
    "readout_tables",
    "run",
    "run_search",
    "saccade_set",
    "search_metrics",
    "search_policy",
    "sense",
    "sense_views",
    "squares_environment",
    "structure_map",
    "structure_metrics",
    "transition_counts",
    "warmup",
]
