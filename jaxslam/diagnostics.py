"""Host-side diagnostics: how many XLA programs a block of code compiled.

``with CompileCounter() as c: ...`` counts the jitted programs lowered to XLA while the block runs
(through JAX's public ``jax.monitoring`` events, one ``jaxpr_to_mlir_module`` per new program:
a new shape, dtype or static argument), so a loop that should reuse one compilation can be
checked: ``c.count == 0`` after a warm-up call. Inner jitted functions traced inside an outer
``jit`` are part of the outer program and not counted separately; small helper programs (e.g. an
array created by ``jnp.ones`` outside any ``jit``) are.
"""

from __future__ import annotations

import threading

from jax import monitoring

__all__ = ["CompileCounter"]

_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_lock = threading.Lock()
_active: list[CompileCounter] = []
_registered = False


def _listener(name: str, duration: float, **kwargs) -> None:
    if name == _EVENT:
        with _lock:
            for c in _active:
                c.count += 1


class CompileCounter:
    """Context manager; ``count`` is the number of programs lowered inside the block (so far)."""

    def __init__(self) -> None:
        self.count = 0

    def __enter__(self) -> CompileCounter:
        global _registered
        with _lock:
            if not _registered:  # one process-wide listener (jax.monitoring has no public removal)
                monitoring.register_event_duration_secs_listener(_listener)
                _registered = True
            self.count = 0
            _active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        with _lock:
            _active.remove(self)
