"""Procedural training and test pairs: shapes, random rigid transforms, resampling and noise.

Host-side NumPy generators seeded by a ``numpy.random.Generator`` (cheap, and nothing to compile:
the jitted training step only sees the arrays). Shapes are scaled into the unit sphere (as
ModelNet40 is for PCRNet) and made asymmetric (boxes with three different sides, open cylinder
sectors, random height fields, offset composites) so that the pose is identifiable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from jaxslam.errors import ConfigError

__all__ = [
    "SHAPE_FAMILIES",
    "PairConfig",
    "RegistrationPair",
    "sample_shape",
    "random_transforms",
    "make_pairs",
    "cloud_pairs",
    "normalise_cloud",
]

SHAPE_FAMILIES = ("box", "cylinder", "surface", "composite")


@dataclass(frozen=True)
class PairConfig:
    """How pairs are made.

    Attributes:
        num_points: points per cloud.
        max_angle_deg: rotations have Euler angles uniform in [-max, max] degrees per axis.
        max_translation: translations uniform in [-max, max] per axis (unit-sphere shapes).
        noise: standard deviation of the Gaussian noise added to every point.
        families: indices into :data:`SHAPE_FAMILIES` to draw from (in turn).
    """

    num_points: int = 256
    max_angle_deg: float = 45.0
    max_translation: float = 1.0
    noise: float = 0.01
    families: tuple[int, ...] = (0, 1, 2, 3)

    def __post_init__(self):
        if int(self.num_points) < 3:
            raise ConfigError(f"PairConfig.num_points must be >= 3, got {self.num_points}")
        if not (self.max_angle_deg >= 0 and self.max_translation >= 0 and self.noise >= 0):
            raise ConfigError(f"PairConfig angles, translation and noise must be >= 0: {self}")
        fams = tuple(int(f) for f in self.families)
        if not fams or any(f < 0 or f >= len(SHAPE_FAMILIES) for f in fams):
            raise ConfigError(
                f"PairConfig.families must index {SHAPE_FAMILIES}, got {self.families}"
            )
        object.__setattr__(self, "families", fams)


class RegistrationPair(NamedTuple):
    """Source clouds, template clouds and the transforms that align them (leading batch axis).

    Attributes:
        source: (B, N, 3) source points (source frame).
        template: (B, N, 3) template points (template frame).
        transform: (B, 4, 4) ground-truth ``T_template_source`` (maps source onto template).
    """

    source: np.ndarray
    template: np.ndarray
    transform: np.ndarray


def _box(shape_rng, rng, n):
    half = np.sort(shape_rng.uniform(0.15, 0.5, 3)) * np.array([1.0, 1.3, 1.7])
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    axis = rng.choice(3, size=n, p=areas / areas.sum())
    sign = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    p = rng.uniform(-1.0, 1.0, (n, 3))
    p[np.arange(n), axis] = sign
    return p * half


def _cylinder(shape_rng, rng, n):
    """An open sector of a capped cylinder (arc of 200-300 degrees): no rotational symmetry."""
    r, h = shape_rng.uniform([0.2, 0.4], [0.45, 1.0])
    span = np.deg2rad(shape_rng.uniform(200.0, 300.0))
    lateral, cap = span * r * h, 0.5 * span * r * r
    on_cap = rng.random(n) < 2 * cap / (lateral + 2 * cap)
    theta = rng.random(n) * span
    u = rng.random((n, 2))
    rho = np.where(on_cap, r * np.sqrt(u[:, 0]), r)
    z = np.where(on_cap, np.where(u[:, 1] < 0.5, -0.5, 0.5) * h, (u[:, 1] - 0.5) * h)
    return np.stack([rho * np.cos(theta), rho * np.sin(theta), z], axis=-1)


def _surface(shape_rng, rng, n):
    """A rough height field over a rectangle: random sinusoids, a Gaussian bump and a slope."""
    size = shape_rng.uniform(0.5, 1.0, 2)
    freq = shape_rng.uniform(-6.0, 6.0, (3, 2))
    phase = shape_rng.uniform(0.0, 2 * np.pi, 3)
    amp = shape_rng.uniform(0.03, 0.12, 3)
    bump = shape_rng.uniform(-0.3, 0.3, 3)
    xy = (rng.random((n, 2)) - 0.5) * size
    z = np.sum(amp * np.sin(xy @ freq.T + phase), axis=-1)
    z = z + 0.15 * np.exp(-np.sum((xy - bump[:2]) ** 2, -1) / 0.02) + 0.1 * bump[2] * xy[:, 0]
    return np.concatenate([xy, z[:, None]], axis=-1)


def _composite(shape_rng, rng, n):
    """Two boxes and a cylinder sector at random offsets and orientations (an asymmetric union)."""
    seeds = shape_rng.integers(0, 2**32, 3)
    scales = (0.7, 0.6, 0.7)
    makers = (_box, _box, _cylinder)
    offsets = shape_rng.uniform(-0.35, 0.35, (3, 3))
    rots = Rotation.from_rotvec(shape_rng.normal(0.0, 1.5, (3, 3))).as_matrix()
    which = rng.choice(3, size=n, p=[0.4, 0.3, 0.3])
    out = np.empty((n, 3))
    for j in range(3):
        m = which == j
        p = makers[j](np.random.default_rng(seeds[j]), rng, int(m.sum())) * scales[j]
        out[m] = p @ rots[j].T + offsets[j]
    return out


_SHAPES = (_box, _cylinder, _surface, _composite)


def sample_shape(
    shape_seed: int, rng: np.random.Generator, family: int, num_points: int, samplings: int = 1
) -> np.ndarray:
    """(samplings, num_points, 3) points (float64) on the shape ``shape_seed`` of
    ``SHAPE_FAMILIES[family]``, centred and scaled into the unit sphere.

    ``shape_seed`` fixes the shape (sizes, offsets) and ``rng`` the points drawn on it, so the
    samplings are independent draws from one shape, normalised alike.
    """
    f = _SHAPES[int(family)]
    pts = f(np.random.default_rng(shape_seed), rng, num_points * samplings)
    c = pts.mean(axis=0)
    r = np.max(np.linalg.norm(pts - c, axis=-1))
    return ((pts - c) / r).reshape(samplings, num_points, 3)


def random_transforms(
    rng: np.random.Generator, count: int, max_angle_deg: float, max_translation: float
) -> np.ndarray:
    """(count, 4, 4) transforms: Euler angles uniform in [-max, max] degrees per axis
    (``R = Rz Ry Rx``), translations uniform in [-max, max] per axis."""
    angles = rng.uniform(-max_angle_deg, max_angle_deg, (count, 3))
    T = np.tile(np.eye(4), (count, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
    T[:, :3, 3] = rng.uniform(-max_translation, max_translation, (count, 3))
    return T


def _finish(rng, templates, sources, config: PairConfig, dtype) -> RegistrationPair:
    T = random_transforms(rng, len(templates), config.max_angle_deg, config.max_translation)
    R, t = T[:, :3, :3], T[:, :3, 3]
    # the source is the resampled shape moved by T^-1: T maps it back onto the template
    sources = np.einsum("bji,bnj->bni", R, sources - t[:, None, :])
    templates = templates + config.noise * rng.standard_normal(templates.shape)
    sources = sources + config.noise * rng.standard_normal(sources.shape)
    return RegistrationPair(sources.astype(dtype), templates.astype(dtype), T.astype(dtype))


def make_pairs(
    seed, count: int, config: PairConfig = PairConfig(), dtype=np.float32
) -> RegistrationPair:
    """``count`` pairs: for each a random shape (the families of ``config`` in turn) sampled
    twice, the source moved by the inverse of a random transform, both noised.

    ``seed``: an int, a sequence of ints (e.g. ``(seed, stream, step)``) or a Generator.
    """
    rng = np.random.default_rng(seed)
    n = config.num_points
    tpl = np.empty((count, n, 3))
    src = np.empty((count, n, 3))
    for i in range(count):
        fam = config.families[i % len(config.families)]
        shape_seed = int(rng.integers(0, 2**63))
        tpl[i], src[i] = sample_shape(shape_seed, rng, fam, n, samplings=2)
    return _finish(rng, tpl, src, config, dtype)


def normalise_cloud(points: np.ndarray) -> np.ndarray:
    """Centre a cloud at its centroid and scale it into the unit sphere (float64)."""
    p = np.asarray(points, np.float64)
    p = p - p.mean(axis=0)
    return p / np.max(np.linalg.norm(p, axis=-1))


def cloud_pairs(
    seed, cloud: np.ndarray, count: int, config: PairConfig = PairConfig(), dtype=np.float32
) -> RegistrationPair:
    """``count`` pairs from one (unit-scaled) cloud: two random subsets of ``num_points`` each,
    a random transform and noise as in :func:`make_pairs` (``families`` is not used)."""
    rng = np.random.default_rng(seed)
    cloud = np.asarray(cloud, np.float64)
    n = config.num_points
    replace = len(cloud) < n
    tpl = np.stack([cloud[rng.choice(len(cloud), n, replace=replace)] for _ in range(count)])
    src = np.stack([cloud[rng.choice(len(cloud), n, replace=replace)] for _ in range(count)])
    return _finish(rng, tpl, src, config, dtype)
