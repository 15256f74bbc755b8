"""Tuned registration configurations (presets), apart from the building blocks they configure.

``lidar_config`` / ``scan_config``: ICP for voxel-downsampled 3D clouds and for 2D scans ordered by
beam angle; ``carmen_odometry_config`` / ``lidar_odometry_config``: scan-to-map ICP odometry for
2D indoor laser logs and 3D spinning LiDAR.
"""

from __future__ import annotations

from jaxslam.registration.icp import ICPConfig
from jaxslam.registration.neighbors import KDTree, ScanWindow, VoxelHash
from jaxslam.registration.odometry import OdometryConfig

__all__ = ["lidar_config", "scan_config", "carmen_odometry_config", "lidar_odometry_config"]


def lidar_config(
    voxel_size: float = 0.25,
    method: str = "p2plane",
    max_correspondence_distance: float = 1.0,
    **overrides,
) -> ICPConfig:
    """The tuned configuration for clouds downsampled with ``voxel_downsample(voxel_size)``.

    Correspondences: a voxel hash with cells of ``voxel_size`` (at most 2 points per bucket: the
    downsampled cloud has one point per cell), 3^d cells searched, so the nearest neighbour is
    exact within ``voxel_size``. Normals: every point of the 2^d cells of ``4 * voxel_size``
    around a point. This is the default of ``jaxslam icp``; on the KITTI pair it meets 2 cm /
    0.05 deg.

    ``method="gicp"`` reproduces small_gicp's GICP: exact nearest neighbours, as its KD-tree
    gives them, for the correspondences (up to the maximum correspondence distance: farther
    pairs are rejected anyway) and for the covariances of each point's 10 nearest points (at
    any distance: the sparse far field of a LiDAR scan depends on it), ``gicp_epsilon`` 1e-3.
    Both searches are SciPy KD-trees on the host (:class:`~jaxslam.registration.neighbors.KDTree`):
    on the KITTI pair they are ~30x faster than the exact voxel-hash search
    (``VoxelHash(exact=True)``, which stays available for accelerators and keeps the search
    pure JAX inside the loop), and give small_gicp's result to 1e-9 m under its stopping
    rule. ``params.max_correspondence_distance`` must not exceed the one given here (the
    correspondence search looks no farther).
    """
    if method == "gicp":
        searches = dict(
            search=KDTree(radius=max_correspondence_distance), normal_search=KDTree(), normal_k=10
        )
    else:
        searches = dict(
            search=VoxelHash(cell_size=voxel_size, capacity=2, block=3),
            normal_search=VoxelHash(cell_size=4 * voxel_size),
        )
    kw = dict(
        method=method,
        max_correspondence_distance=max_correspondence_distance,
        max_iterations=30,
        translation_eps=1e-4,
        rotation_eps=1e-4,
        **searches,
    )
    kw.update(overrides)
    return ICPConfig(**kw)


def scan_config(
    angle_min: float,
    angle_increment: float,
    method: str = "p2plane",
    max_correspondence_distance: float = 0.5,
    half_width: int | None = None,
    band: bool = True,
    segment_beams: int = 15,
    **overrides,
) -> ICPConfig:
    """The configuration for 2D scans ordered by beam angle (CARMEN, RPLIDAR after sorting).

    Default: the band search in segments of ``segment_beams`` consecutive beams, each segment with
    its own beam shift, comparing ``2 * half_width + 1`` beams (half_width 4); on 1024 Intel
    pairs it is as accurate as the per-point projected window (``band=False``, half_width 8) and
    faster (``benchmarks/icp.py``). ``segment_beams=0`` gives one band per pair (fastest, less
    accurate near the sensor). PCA normals of 5 beams.
    """
    if half_width is None:
        half_width = 4 if band else 8
    win = ScanWindow(
        angle_min, angle_increment, half_width=half_width, band=band, segment_beams=segment_beams
    )
    kw = dict(
        method=method,
        max_correspondence_distance=max_correspondence_distance,
        search=win,
        normal_search=ScanWindow(angle_min, angle_increment, half_width=2),
        normal_k=5,
        max_iterations=30,
        translation_eps=1e-4,
        rotation_eps=1e-4,
    )
    kw.update(overrides)
    return ICPConfig(**kw)


def carmen_odometry_config(**overrides) -> OdometryConfig:
    """Settings for 2D indoor laser logs (CARMEN, 180-361 beams, tens of metres)."""
    kw = dict(
        icp=ICPConfig(
            method="p2plane",
            kernel="geman_mcclure",
            search=VoxelHash(cell_size=0.25, capacity=8, block=3),
            normal_search=VoxelHash(cell_size=0.5),
            max_iterations=30,
            translation_eps=1e-4,
            rotation_eps=1e-4,
        ),
        scan_voxel=0.05,
        scan_capacity=400,
        map_scans=20,
        initial_threshold=1.0,
        min_motion=0.05,
        max_range=3.0,
        min_threshold=0.2,
        max_threshold=1.5,
    )
    kw.update(overrides)
    return OdometryConfig(**kw)


def lidar_odometry_config(**overrides) -> OdometryConfig:
    """Settings for 3D spinning LiDAR (KITTI-like)."""
    return OdometryConfig(**overrides)
