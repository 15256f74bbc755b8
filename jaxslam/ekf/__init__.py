"""EKF-SLAM (2D, range-bearing landmarks): models, state, and the init/predict/update/step/run kernels.

Example::

    import jax, jax.numpy as jnp
    from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, run
    from jaxslam.sim.worlds import CloisterScenario, simulate

    sc = CloisterScenario()
    sim = simulate(jax.random.PRNGKey(0), sc)
    cfg = EkfConfig(capacity=36, association="indexed")
    state, info = run(init_state(jnp.asarray(sc.start), 36), sim.controls,
                      Measurements(sim.z, sim.ids, sim.mask), EkfParams.from_std(sc.q, sc.s), cfg, sim.truth)
"""

from jaxslam.ekf.filter import Measurements, initialize, predict, robot_nees, run, step, update
from jaxslam.ekf.models import (
    AckermannGeometry,
    ackermann_motion,
    inverse_range_bearing,
    odometry_motion,
    range_bearing,
    unicycle_motion,
)
from jaxslam.ekf.state import (
    EkfConfig,
    EkfParams,
    EkfState,
    InitResult,
    StepInfo,
    UpdateResult,
    UpdateStats,
    init_state,
    landmark_estimates,
)

__all__ = [
    "AckermannGeometry",
    "EkfConfig",
    "EkfParams",
    "EkfState",
    "Measurements",
    "StepInfo",
    "UpdateResult",
    "UpdateStats",
    "InitResult",
    "ackermann_motion",
    "init_state",
    "initialize",
    "inverse_range_bearing",
    "landmark_estimates",
    "odometry_motion",
    "predict",
    "range_bearing",
    "robot_nees",
    "run",
    "step",
    "unicycle_motion",
    "update",
]
