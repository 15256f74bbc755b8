"""Mapping: log-odds occupancy grids from 2D scans and poses (map_server files live in ``io``), and
path planning on them (inflation, A*/Dijkstra, a jittable wavefront)."""

from jaxslam.mapping.occupancy import (
    OccupancyConfig,
    OccupancyGrid,
    grid_bounds,
    occupancy_grid,
    probabilities,
)
from jaxslam.mapping.planning import (
    DistanceField,
    PathResult,
    PlanningGrid,
    WavefrontConfig,
    astar,
    cell_to_world,
    descend,
    dijkstra,
    distance_field,
    distance_fields,
    plan_many,
    plan_route,
    planning_grid,
    shortest_path,
    world_to_cell,
)

__all__ = [
    "OccupancyConfig",
    "OccupancyGrid",
    "grid_bounds",
    "occupancy_grid",
    "probabilities",
    "DistanceField",
    "PathResult",
    "PlanningGrid",
    "WavefrontConfig",
    "astar",
    "cell_to_world",
    "descend",
    "dijkstra",
    "distance_field",
    "distance_fields",
    "plan_many",
    "plan_route",
    "planning_grid",
    "shortest_path",
    "world_to_cell",
]
