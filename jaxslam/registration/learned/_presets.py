"""Ready-made PCRNet shapes and training settings (building blocks live in the other modules)."""

from __future__ import annotations

from jaxslam.errors import ConfigError
from jaxslam.registration.learned._data import PairConfig
from jaxslam.registration.learned._model import PCRNetConfig
from jaxslam.registration.learned._train import TrainConfig

__all__ = ["WIDTHS", "pcrnet_config", "train_config"]

WIDTHS = ("full", "small", "tiny")

_SHAPES = {
    # the reference implementation's layers
    "full": ((64, 64, 64, 128, 1024), (1024, 1024, 512, 512, 256)),
    # what trains on a CPU in minutes
    "small": ((32, 64, 128), (128, 64)),
    # what trains in a test in seconds
    "tiny": ((16, 32), (32,)),
}


def pcrnet_config(width: str = "full", iterations: int = 8) -> PCRNetConfig:
    """The network of ``width`` (``"full"``: the reference PCRNet; ``"small"``; ``"tiny"``)."""
    if width not in _SHAPES:
        raise ConfigError(f"unknown PCRNet width {width!r}; choose one of {WIDTHS}")
    point, head = _SHAPES[width]
    return PCRNetConfig(point, head, iterations)


def train_config(width: str = "full", steps: int | None = None, **overrides) -> TrainConfig:
    """Training settings for ``width``: the reference's (1,024 points, batch 32, lr 1e-3, decay
    0.7) for ``"full"``, fewer points and a faster decay for the CPU-sized networks."""
    if width not in _SHAPES:
        raise ConfigError(f"unknown PCRNet width {width!r}; choose one of {WIDTHS}")
    if width == "full":
        base = dict(steps=20000, batch_size=32, decay_steps=2500, pairs=PairConfig(num_points=1024))
    elif width == "small":
        base = dict(
            steps=1500,
            batch_size=32,
            learning_rate=3e-3,
            decay_steps=400,
            pairs=PairConfig(num_points=128),
        )
    else:
        base = dict(
            steps=200,
            batch_size=16,
            learning_rate=3e-3,
            decay_steps=100,
            pairs=PairConfig(num_points=64),
        )
    if steps is not None:
        base["steps"] = int(steps)
    base.update(overrides)
    return TrainConfig(**base)
