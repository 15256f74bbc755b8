"""Versioned PCRNet checkpoints in a plain ``.npz`` (no pickle).

Layout (schema version 1): ``schema`` (the format name), ``schema_version`` (int), ``config``
(JSON of :class:`PCRNetConfig`), ``metadata`` (JSON, free-form: training settings, figures),
and one array per layer, ``encoder/<i>/weight``, ``encoder/<i>/bias``, ``head/<i>/weight``,
``head/<i>/bias``. Loading checks the schema, the version and every layer's shape against the
config, and raises :class:`~jaxslam.errors.CheckpointError` naming the file otherwise.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxslam.errors import CheckpointError, ConfigError
from jaxslam.io.atomic import atomic_path
from jaxslam.registration.learned._model import Dense, PCRNetConfig, PCRNetParams

__all__ = ["SCHEMA", "SCHEMA_VERSION", "Checkpoint", "save_checkpoint", "load_checkpoint"]

SCHEMA = "jaxslam.pcrnet"
SCHEMA_VERSION = 1


class Checkpoint(NamedTuple):
    """A loaded checkpoint: weights, the network shape and the saved metadata."""

    params: PCRNetParams
    config: PCRNetConfig
    metadata: dict[str, Any]


def _config_dict(config: PCRNetConfig) -> dict[str, Any]:
    return {
        "point_widths": list(config.point_widths),
        "head_widths": list(config.head_widths),
        "iterations": config.iterations,
        "center": config.center,
    }


def save_checkpoint(
    path: str | Path,
    params: PCRNetParams,
    config: PCRNetConfig,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write ``params`` (and ``config``, ``metadata``) to ``path`` (``.npz``); return the path."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "schema": np.asarray(SCHEMA),
        "schema_version": np.asarray(SCHEMA_VERSION, np.int64),
        "config": np.asarray(json.dumps(_config_dict(config))),
        "metadata": np.asarray(json.dumps(metadata or {})),
    }
    for part in ("encoder", "head"):
        for i, layer in enumerate(getattr(params, part)):
            arrays[f"{part}/{i}/weight"] = np.asarray(layer.weight)
            arrays[f"{part}/{i}/bias"] = np.asarray(layer.bias)
    path.parent.mkdir(parents=True, exist_ok=True)
    with (
        atomic_path(path) as tmp,
        open(tmp, "wb") as f,
    ):  # a file object: np.savez would append ".npz" to a bare name
        np.savez(f, **arrays)
    return path


def _expected_shapes(config: PCRNetConfig):
    enc = (3,) + config.point_widths
    head = (2 * config.point_widths[-1],) + config.head_widths + (7,)
    return {
        "encoder": [(enc[i], enc[i + 1]) for i in range(len(enc) - 1)],
        "head": [(head[i], head[i + 1]) for i in range(len(head) - 1)],
    }


def load_checkpoint(path: str | Path, dtype=None) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the ``.npz`` file.
        dtype: cast the weights to this dtype (None: as stored).

    Raises:
        CheckpointError: not a readable npz (e.g. truncated), another schema or version, a
            missing layer, or a layer whose shape does not match the stored config.
        DataNotFoundError / FileNotFoundError: the file does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise CheckpointError(path, f"not a readable npz checkpoint (truncated?): {e}") from e
    for key in ("schema", "schema_version", "config"):
        if key not in data:
            raise CheckpointError(path, f"missing {key!r}: not a {SCHEMA} checkpoint")
    if str(data["schema"]) != SCHEMA:
        raise CheckpointError(path, f"schema {str(data['schema'])!r}, expected {SCHEMA!r}")
    version = int(data["schema_version"])
    if version != SCHEMA_VERSION:
        raise CheckpointError(
            path, f"schema version {version}, this jaxslam reads version {SCHEMA_VERSION}"
        )
    try:
        cfg = json.loads(str(data["config"]))
        config = PCRNetConfig(
            tuple(cfg["point_widths"]),
            tuple(cfg["head_widths"]),
            int(cfg["iterations"]),
            bool(cfg["center"]),
        )
        metadata = json.loads(str(data.get("metadata", "{}")))
    except (ValueError, KeyError, TypeError, ConfigError) as e:
        raise CheckpointError(path, f"invalid config or metadata: {e}") from e
    parts = {}
    for part, shapes in _expected_shapes(config).items():
        layers = []
        for i, (n_in, n_out) in enumerate(shapes):
            w, b = data.get(f"{part}/{i}/weight"), data.get(f"{part}/{i}/bias")
            if w is None or b is None:
                raise CheckpointError(path, f"layer {part}/{i} missing")
            if w.shape != (n_in, n_out) or b.shape != (n_out,):
                raise CheckpointError(
                    path,
                    f"layer {part}/{i} has shapes {w.shape}, {b.shape}; config expects "
                    f"{(n_in, n_out)}, {(n_out,)}",
                )
            dt = w.dtype if dtype is None else dtype
            layers.append(Dense(jnp.asarray(w, dt), jnp.asarray(b, dt)))
        parts[part] = tuple(layers)
    return Checkpoint(PCRNetParams(parts["encoder"], parts["head"]), config, metadata)
