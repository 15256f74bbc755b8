"""jaxtyping aliases shared by all kernels."""

from __future__ import annotations

from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

__all__ = ["Array", "Bool", "Float", "Int", "Key", "Scalar", "Mask", "Cov", "Vec"]

Key = PRNGKeyArray
Scalar = Float[Array, ""]
Mask = Bool[Array, "..."]
Cov = Float[Array, "... n n"]
Vec = Float[Array, "... n"]
