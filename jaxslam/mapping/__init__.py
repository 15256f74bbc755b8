"""Mapping: log-odds occupancy grids from 2D scans and poses (map_server files live in ``io``)."""

from jaxslam.mapping.occupancy import (
    OccupancyConfig,
    OccupancyGrid,
    grid_bounds,
    occupancy_grid,
    probabilities,
)

__all__ = ["OccupancyConfig", "OccupancyGrid", "grid_bounds", "occupancy_grid", "probabilities"]
