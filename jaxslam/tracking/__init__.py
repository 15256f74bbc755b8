"""Multi-target tracking: point and extended-target GM-PHD filters, partitioning, OSPA/GOSPA.

Kernels are pure functions with static shapes (fixed capacities + masks), usable under
``jit``/``vmap``/``grad``:

- ``gmphd``: point-target GM-PHD (Vo & Ma 2006): ``predict``, ``update``, ``step``, ``run``;
  ``stonesoup_settings`` for Stone Soup's rules.
- ``etphd``: extended-target GM-PHD (Granström, Lundquist, Orguner 2012) with distance
  partitioning, k-means sub-partitioning and an occlusion-aware detection probability.
- ``mixture``: fixed-capacity Gaussian mixtures, merging, capping and state extraction.
- ``metrics``: OSPA, GOSPA (exact Hungarian assignment), cardinality error.
"""

from jaxslam.tracking import etphd, gmphd, metrics, mixture, partition
from jaxslam.tracking.etphd import ETPHDConfig, occlusion_pd
from jaxslam.tracking.evaluate import evaluate_run, ospa_sequence
from jaxslam.tracking.gmphd import PHDConfig, PHDInfo, PHDParams, cv_model, vo_ma_params
from jaxslam.tracking.metrics import gospa, ospa
from jaxslam.tracking.mixture import GaussianMixture, extract_states
from jaxslam.tracking.partition import PartitionConfig, distance_partitions

__all__ = [
    "etphd",
    "gmphd",
    "metrics",
    "mixture",
    "partition",
    "ETPHDConfig",
    "PHDConfig",
    "PHDInfo",
    "PHDParams",
    "PartitionConfig",
    "GaussianMixture",
    "cv_model",
    "vo_ma_params",
    "occlusion_pd",
    "distance_partitions",
    "extract_states",
    "ospa",
    "gospa",
    "ospa_sequence",
    "evaluate_run",
]
