"""Siamese PointNet and (iterative) PCRNet as plain JAX pytrees.

PCRNet (Sarode et al. 2019, "PCRNet: Point Cloud Registration Network using PointNet Encoding"):
a PointNet encoder shared by both clouds (point-wise layers with ReLU, then a symmetric max-pool
to one global feature per cloud), the two features concatenated, and fully connected layers that
regress seven numbers: a translation (3) and a quaternion (4, normalised). The iterative variant
applies the estimate to the source and repeats, composing the transforms.

Every function here works on one pair; ``jax.vmap`` gives the batch (weights are shared, so the
point-wise layers become one matrix product over all points of the batch).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jaxlie

from jaxslam._types import Array, Bool, Float
from jaxslam.errors import ConfigError

__all__ = [
    "PCRNetConfig",
    "Dense",
    "PCRNetParams",
    "PCRNetResult",
    "init_params",
    "encode",
    "apply",
    "iterative",
]


@dataclass(frozen=True)
class PCRNetConfig:
    """Static network shape (hashable: use it as a static argument).

    Attributes:
        point_widths: output widths of the shared point-wise layers (the input width is 3); the
            last one is the global feature size. Reference: (64, 64, 64, 128, 1024).
        head_widths: hidden widths of the fully connected head on the concatenated features;
            a final layer of width 7 follows. Reference: (1024, 1024, 512, 512, 256).
        iterations: PCRNet iterations of :func:`iterative` (reference: 8).
        center: move both clouds to their centroids before the network and put the centroid
            offset back into the translation afterwards, so that the network learns the rotation
            and a residual translation only (the reference feeds raw coordinates).
    """

    point_widths: tuple[int, ...] = (64, 64, 64, 128, 1024)
    head_widths: tuple[int, ...] = (1024, 1024, 512, 512, 256)
    iterations: int = 8
    center: bool = True

    def __post_init__(self):
        widths = tuple(self.point_widths) + tuple(self.head_widths)
        if len(self.point_widths) < 1 or any(int(w) < 1 for w in widths):
            raise ConfigError(
                f"PCRNetConfig widths must be positive and point_widths non-empty, got "
                f"point_widths={self.point_widths}, head_widths={self.head_widths}"
            )
        if int(self.iterations) < 1:
            raise ConfigError(f"PCRNetConfig.iterations must be >= 1, got {self.iterations}")
        object.__setattr__(self, "point_widths", tuple(int(w) for w in self.point_widths))
        object.__setattr__(self, "head_widths", tuple(int(w) for w in self.head_widths))


class Dense(NamedTuple):
    """One affine layer ``x @ weight + bias``."""

    weight: Float[Array, "i o"]
    bias: Float[Array, " o"]


class PCRNetParams(NamedTuple):
    """Network weights: the shared encoder layers and the head (its last layer outputs 7)."""

    encoder: tuple[Dense, ...]
    head: tuple[Dense, ...]


class PCRNetResult(NamedTuple):
    """Output of :func:`iterative`.

    Attributes:
        transform: estimated ``T_template_source`` (maps source points onto the template).
        iterates: the composed estimate after each iteration (SE3 with a leading axis).
    """

    transform: jaxlie.SE3
    iterates: jaxlie.SE3


def _layer(key, n_in: int, n_out: int, dtype, scale: float | None = None) -> Dense:
    # He initialisation for ReLU layers
    std = jnp.sqrt(2.0 / n_in) if scale is None else scale
    w = jax.random.normal(key, (n_in, n_out), dtype) * jnp.asarray(std, dtype)
    return Dense(w, jnp.zeros((n_out,), dtype))


def init_params(key: Array, config: PCRNetConfig, dtype=jnp.float32) -> PCRNetParams:
    """Random weights; the output layer starts near the identity transform.

    The last layer's weights are small and its bias is the identity (zero translation, unit
    quaternion), so an untrained network returns nearly the identity instead of a random pose.
    """
    enc_w = (3,) + config.point_widths
    head_w = (2 * config.point_widths[-1],) + config.head_widths
    keys = jax.random.split(key, len(enc_w) + len(head_w))
    encoder = tuple(_layer(keys[i], enc_w[i], enc_w[i + 1], dtype) for i in range(len(enc_w) - 1))
    head = [
        _layer(keys[len(enc_w) + i], head_w[i], head_w[i + 1], dtype)
        for i in range(len(head_w) - 1)
    ]
    last = _layer(keys[-1], head_w[-1], 7, dtype, scale=1e-3)
    last = Dense(last.weight, jnp.asarray([0, 0, 0, 1, 0, 0, 0], dtype))
    return PCRNetParams(encoder, tuple(head) + (last,))


def encode(
    encoder: tuple[Dense, ...], points: Float[Array, "N 3"], mask: Bool[Array, " N"] | None = None
) -> Float[Array, " F"]:
    """PointNet global feature: shared point-wise ReLU layers, max-pool over the valid points."""
    h = points
    for layer in encoder:
        h = jax.nn.relu(h @ layer.weight + layer.bias)
    if mask is not None:
        h = jnp.where(mask[:, None], h, 0.0)  # ReLU features are >= 0, so 0 never wins the max
    return jnp.max(h, axis=0)


def _head(head: tuple[Dense, ...], feature: Float[Array, " F2"]) -> jaxlie.SE3:
    h = feature
    for layer in head[:-1]:
        h = jax.nn.relu(h @ layer.weight + layer.bias)
    out = h @ head[-1].weight + head[-1].bias
    q = out[3:]
    q = q / jnp.sqrt(jnp.sum(q * q) + jnp.finfo(q.dtype).tiny)
    return jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3(q), out[:3])


def apply(
    params: PCRNetParams,
    source: Float[Array, "N 3"],
    template: Float[Array, "M 3"],
    source_mask: Bool[Array, " N"] | None = None,
    template_mask: Bool[Array, " M"] | None = None,
) -> jaxlie.SE3:
    """One PCRNet pass on the clouds as given (no centring): the estimated ``T_template_source``.

    :func:`iterative` with ``iterations=1`` is the single-pass PCRNet with the config's centring.
    """
    f = jnp.concatenate(
        [
            encode(params.encoder, source, source_mask),
            encode(params.encoder, template, template_mask),
        ]
    )
    return _head(params.head, f)


def iterative(
    params: PCRNetParams,
    source: Float[Array, "N 3"],
    template: Float[Array, "M 3"],
    config: PCRNetConfig,
    source_mask: Bool[Array, " N"] | None = None,
    template_mask: Bool[Array, " M"] | None = None,
    iterations: int | None = None,
    init: jaxlie.SE3 | None = None,
) -> PCRNetResult:
    """Iterative PCRNet: ``T <- f(T source, template) T``, ``iterations`` times (default config's).

    The template feature is computed once. ``init`` is the starting estimate (identity if None).
    """
    n = config.iterations if iterations is None else int(iterations)
    dt = source.dtype
    identity = jaxlie.SE3(jnp.asarray(jaxlie.SE3.identity().parameters(), dt))
    if init is None:
        init = identity
    if config.center:
        c_s = _centroid(source, source_mask)
        c_t = _centroid(template, template_mask)
        source, template = source - c_s, template - c_t
        to_t = _translation(c_t)
        from_s = _translation(-c_s)
        init = _compose(_compose(_translation(-c_t), init), _translation(c_s))
    f_t = encode(params.encoder, template, template_mask)

    def body(T, _):
        moved = source @ T.rotation().as_matrix().T + T.translation()
        f_s = encode(params.encoder, moved, source_mask)
        delta = _head(params.head, jnp.concatenate([f_s, f_t]))
        T = _compose(delta, T)
        return T, T.parameters()

    T, its = jax.lax.scan(body, init, None, length=n)
    its = jaxlie.SE3(its)
    if config.center:
        T = _compose(_compose(to_t, T), from_s)
        its = jax.vmap(lambda a: _compose(_compose(to_t, a), from_s))(its)
    return PCRNetResult(T, its)


def _compose(a: jaxlie.SE3, b: jaxlie.SE3) -> jaxlie.SE3:
    """``a @ b`` written out (Hamilton product), keeping the inputs' dtype under x64."""
    pa, pb = a.parameters(), b.parameters()
    w1, x1, y1, z1 = pa[0], pa[1], pa[2], pa[3]
    w2, x2, y2, z2 = pb[0], pb[1], pb[2], pb[3]
    q = jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
    t = a.rotation().as_matrix() @ pb[4:] + pa[4:]
    return jaxlie.SE3(jnp.concatenate([q, t]).astype(pa.dtype))


def _translation(t):
    # built by hand: jaxlie's from_translation makes its identity rotation in the default dtype
    return jaxlie.SE3(jnp.concatenate([jnp.asarray([1, 0, 0, 0], t.dtype), t]))


def _centroid(points, mask):
    if mask is None:
        return jnp.mean(points, axis=0)
    w = mask.astype(points.dtype)
    return jnp.sum(points * w[:, None], axis=0) / jnp.maximum(jnp.sum(w), 1.0)
