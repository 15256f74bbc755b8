"""Registration: batched ICP (2D/3D, point-to-point and point-to-plane), neighbour search, voxel
downsampling, normals, and scan-to-map ICP odometry as one ``lax.scan``.

Example::

    import jax
    from jaxslam.registration import Cloud, icp, lidar_config, voxel_downsample

    cfg = lidar_config(0.25)                       # tuned for 0.25 m voxels
    s = voxel_downsample(src_xyz, None, 0.25, 32768)
    t = voxel_downsample(tgt_xyz, None, 0.25, 32768)
    res = jax.jit(icp, static_argnames="config")(Cloud(s.points, s.mask), Cloud(t.points, t.mask),
                                                 config=cfg)
    res.transform.as_matrix()                      # T_target_source (4x4)
"""

from jaxslam.registration.correlative import (
    CorrelativeConfig,
    CorrelativeParams,
    correlative_match,
)
from jaxslam.registration.icp import (
    Cloud,
    ICPConfig,
    ICPParams,
    ICPResult,
    PreparedTarget,
    icp,
    icp_batch,
    identity_like,
    prepare_target,
    transform_points,
)
from jaxslam.registration.neighbors import (
    BruteForce,
    KDTree,
    NeighborIndex,
    ScanWindow,
    VoxelHash,
    build_index,
    k_nearest,
    nearest,
)
from jaxslam.registration.normals import estimate_normals
from jaxslam.registration.odometry import (
    OdometryConfig,
    OdometryInfo,
    OdometryState,
    odometry_init,
    odometry_step,
    run_odometry,
)
from jaxslam.registration.presets import (
    carmen_odometry_config,
    lidar_config,
    lidar_odometry_config,
    scan_config,
)
from jaxslam.registration.voxel import Downsampled, voxel_downsample
from jaxslam.robust import robust_weight

__all__ = [
    "Cloud",
    "ICPConfig",
    "ICPParams",
    "ICPResult",
    "PreparedTarget",
    "icp",
    "icp_batch",
    "identity_like",
    "lidar_config",
    "scan_config",
    "prepare_target",
    "robust_weight",
    "transform_points",
    "BruteForce",
    "ScanWindow",
    "VoxelHash",
    "KDTree",
    "CorrelativeConfig",
    "CorrelativeParams",
    "correlative_match",
    "NeighborIndex",
    "build_index",
    "nearest",
    "k_nearest",
    "estimate_normals",
    "OdometryConfig",
    "OdometryInfo",
    "OdometryState",
    "carmen_odometry_config",
    "lidar_odometry_config",
    "odometry_init",
    "odometry_step",
    "run_odometry",
    "Downsampled",
    "voxel_downsample",
]
