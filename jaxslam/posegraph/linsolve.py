"""Sparse direct solve of the (damped) normal equations, behind ``jax.pure_callback``.

Why a host-side sparse factorisation and not conjugate gradients inside XLA (measured, see
``/work/shared/PERFORMANCE.md`` and ``benchmarks/pose_graph.py``): on these 2-core CPUs the peer
JAX library needs 3.2 s per M3500 solve with CG against 0.1 s with a sparse Cholesky, and CG ends
in a bad minimum on manhattan. Pose-graph normal equations have a fixed sparsity pattern per
graph (one d x d block per pose and per edge), so a fill-reducing ordering and the symbolic
factorisation are computed once per pattern and only the numeric factorisation is redone at each
iteration. In 2D we use QDLDL (``pip install qdldl``: LDL^T with an AMD ordering, ``update()``
reuses the symbolic analysis): 16 ms on an M3500-sized system against 38 ms for SciPy's SuperLU. SciPy's
``splu`` (SuperLU, COLAMD ordering) is the fallback when qdldl is not installed, or on request:
2-4x slower in 2D, and 4x slower on sphere2500 (1.6 s per factorisation against 0.4 s).

3D graphs: their 6x6 blocks and denser loop structure give large fill (L has 1.5 M entries on
sphere2500), and QDLDL is a scalar (non-supernodal) up-looking LDL^T: 1.1-1.4 s per numeric
factorisation there, the bulk of a cold solve (measured on a loaded 2-core machine: pattern
0.3-0.5 s, QDLDL analysis + first factorisation 1.3-1.5 s, four refactorisations 5.3-5.5 s,
linearisation and the rest ~1.5 s, against 3.3 s for GTSAM's whole LM in the same run). CHOLMOD's
supernodal Cholesky (through cvxopt, whose PyPI wheels bundle SuiteSparse: no system headers)
factors the same matrix in 0.16-0.24 s after a 0.05-0.09 s analysis (its simplicial mode: 1.7 s;
cholespy, also CHOLMOD from pip: 1.4 s per solve as it re-analyses each time). So ``"auto"`` uses
CHOLMOD for 6x6 pose blocks and QDLDL for the rest; an ArithmeticError of CHOLMOD (not positive
definite) falls back to QDLDL's LDL^T for that solve.

The JAX side computes every factor's Jacobian blocks and its ``J^T W J`` block; the host receives
these dense blocks plus the factor-to-variable index arrays, scatters them into the upper
triangle of a CSC matrix through a cached index map, factorises and solves in float64, and
returns the step in the caller's dtype. Under ``vmap`` the callback receives the whole batch and
loops over it (one factorisation per graph).
"""

from __future__ import annotations

from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from jaxslam.errors import ConfigError

__all__ = [
    "sparse_solve", "dense_solve", "available_backends", "assemble_csc", "clear_cache",
    "SparsityPattern",
]  # fmt: skip

try:  # pragma: no cover - depends on the environment
    import qdldl as _qdldl
except Exception:  # pragma: no cover
    _qdldl = None

try:  # pragma: no cover - depends on the environment
    import cvxopt as _cvxopt
    import cvxopt.cholmod as _cholmod

    _cholmod.options["supernodal"] = 2  # CHOLMOD's own choice (supernodal on pose graphs)
except Exception:  # pragma: no cover
    _cvxopt = _cholmod = None


def available_backends() -> tuple[str, ...]:
    """Linear solvers usable here, preferred first: ``"cvxopt"`` (CHOLMOD) and ``"qdldl"`` when
    installed, always ``"splu"``."""
    out = ("cvxopt",) if _cholmod is not None else ()
    out += ("qdldl",) if _qdldl is not None else ()
    return out + ("splu",)


def _block_size(idx_list: list[np.ndarray], n: int) -> int:
    """The largest b in (6, 3, 2) such that every factor's indices are whole, aligned b-blocks
    (pose-graph factors touch d consecutive unknowns d*p .. d*p+d-1 per pose); 1 when none is."""
    for b in (6, 3, 2):
        if n % b:
            continue
        ok = True
        for idx in idx_list:
            F, m = idx.shape
            if m % b:
                ok = False
                break
            if F == 0:
                continue
            blk = idx.reshape(F, m // b, b)
            if np.any(blk[:, :, 0] % b) or np.any(blk != blk[:, :, :1] + np.arange(b)):
                ok = False
                break
        if ok:
            return b
    return 1


class SparsityPattern:
    """Index map from the flattened factor blocks (+ diagonal) to an upper-triangular CSC.

    ``inv`` gives every flattened entry its position in the CSC data array (``nnz``, a dummy slot
    that is dropped, for entries below the diagonal); duplicates are summed by ``bincount``. When the factors touch
    aligned b x b variable blocks (every pose graph) the map is built from the unique block pairs
    (one sort over ~F k^2 block keys instead of ~F m^2 / 2 scalar keys: 0.02 s against 0.3-0.5 s
    on sphere2500, which a user solving a graph once pays in full).
    """

    def __init__(self, idx_list: list[np.ndarray], n: int, *, blocked: bool = True):
        # blocked=False forces the scalar builder (same matrix; the reference of the blocked one)
        b = _block_size(idx_list, n) if blocked else 1
        if b > 1:
            self._init_blocked(idx_list, n, b)
        else:
            self._init_scalar(idx_list, n)
        self.n = n
        self.block = b
        self.solver = None  # qdldl.Solver with this pattern, reused by update()
        self.cvx = None  # (cvxopt spmatrix with this pattern, its CHOLMOD symbolic factor)
        self.idx_f = None  # the flattened indices it was built from (cache lookup)

    def _init_scalar(self, idx_list, n):
        rows, cols = [], []
        for idx in idx_list:
            m = idx.shape[1]
            rows.append(np.repeat(idx[:, :, None], m, axis=2).reshape(-1))
            cols.append(np.repeat(idx[:, None, :], m, axis=1).reshape(-1))
        rows.append(np.arange(n))
        cols.append(np.arange(n))
        r = np.concatenate(rows).astype(np.int64)
        c = np.concatenate(cols).astype(np.int64)
        sel = r <= c
        key = c[sel] * n + r[sel]  # CSC order: by column, then row
        uniq, inv = np.unique(key, return_inverse=True)
        self.nnz = uniq.shape[0]
        self.inv = np.full(r.shape[0], self.nnz, np.int64)  # below the diagonal: dummy slot
        self.inv[sel] = inv
        self.indices = (uniq % n).astype(np.int32)
        colsu = uniq // n
        self.indptr = np.searchsorted(colsu, np.arange(n + 1)).astype(np.int32)

    def _init_blocked(self, idx_list, n, b):
        nb = n // b
        ar = np.arange(b)
        # unique upper block pairs (bi <= bj), every diagonal block included (the damping)
        bis, bjs = [np.arange(nb)], [np.arange(nb)]
        per_type = []
        for idx in idx_list:
            F, m = idx.shape
            k = m // b
            B = idx[:, ::b].astype(np.int64) // b  # (F, k) block ids
            bi = np.broadcast_to(B[:, :, None], (F, k, k))
            bj = np.broadcast_to(B[:, None, :], (F, k, k))
            per_type.append((F, m, k, bi, bj))
            keep = bi <= bj
            bis.append(bi[keep])
            bjs.append(bj[keep])
        bi_all = np.concatenate(bis)
        bj_all = np.concatenate(bjs)
        ukey, uinv = np.unique(bj_all * nb + bi_all, return_inverse=True)
        ubi, ubj = ukey % nb, ukey // nb
        cnt = np.bincount(ubj, minlength=nb)  # block rows per block column (diagonal last)
        first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        rank = np.arange(ukey.shape[0]) - first[ubj]
        off = cnt - 1  # strictly-upper blocks per block column
        colnnz = (b * off[:, None] + ar[None, :] + 1).reshape(-1)  # per scalar column
        indptr = np.concatenate([[0], np.cumsum(colnnz)]).astype(np.int64)
        self.nnz = int(indptr[-1])
        self.indptr = indptr.astype(np.int32)
        indices = np.empty(self.nnz, np.int32)
        # rows of every stored entry: pair p, row r, column cc with r <= cc on diagonal blocks
        r_, c_ = np.meshgrid(ar, ar, indexing="ij")
        diagp = ubi == ubj
        valid = (~diagp[:, None, None]) | (r_ <= c_)[None]
        pos = indptr[ubj[:, None, None] * b + c_[None]] + b * rank[:, None, None] + r_[None]
        rows = ubi[:, None, None] * b + r_[None]
        indices[pos[valid]] = rows[valid]
        self.indices = indices
        # every flattened entry (f, a*b + r, c*b + cc), in its memory order (f, a, r, c, cc), ->
        # its CSC position, or nnz (a dummy slot) when it lies below the diagonal
        invs = []
        u = len(bis[0])
        colstart = indptr[:-1].reshape(nb, b)
        for F, _m, k, bi, bj in per_type:
            keep = bi <= bj  # (F, k, k)
            nk = int(keep.sum())
            pidx = np.zeros((F, k, k), np.int64)
            pidx[keep] = uinv[u : u + nk]
            u += nk
            base = b * rank[pidx]  # (F, k, k)
            pos = (
                colstart[bj][:, :, None, :, :]  # (F, a, 1, c, cc)
                + base[:, :, None, :, None]
                + ar[None, None, :, None, None]
            )
            strict = (bi < bj)[:, :, None, :, None]
            diag = (bi == bj)[:, :, None, :, None] & (ar[:, None, None] <= ar[None, None, :])
            invs.append(np.where(strict | diag, pos, self.nnz).reshape(-1))
        s_ = np.arange(n)
        pd = uinv[: len(bis[0])]  # the diagonal block pair of every block column
        invs.append(indptr[s_] + b * rank[pd[s_ // b]] + s_ % b)
        self.inv = np.concatenate(invs)

    def matrix(self, flat_vals: np.ndarray) -> sp.csc_matrix:
        data = np.bincount(self.inv, weights=flat_vals, minlength=self.nnz + 1)[: self.nnz]
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


_CACHE: OrderedDict[tuple, list[SparsityPattern]] = OrderedDict()
_CACHE_SIZE = 64


def clear_cache() -> None:
    """Forget cached sparsity patterns and symbolic factorisations."""
    _CACHE.clear()


def _pattern_flat(idx_f: np.ndarray, shapes: tuple, n: int) -> SparsityPattern:
    """The cached pattern of these index arrays (given flattened, as floats, in ``shapes``).

    Keyed by the shapes, then found by exact comparison with the stored indices (one memcmp-speed
    pass; hashing them cost up to 0.3 ms per solve)."""
    key = (n, shapes)
    pats = _CACHE.get(key)
    if pats is not None:
        _CACHE.move_to_end(key)
        for k, pat in enumerate(pats):
            if np.array_equal(pat.idx_f, idx_f):
                if k:
                    pats.insert(0, pats.pop(k))
                return pat
    idx_list, o = [], 0
    for shp in shapes:
        size = int(np.prod(shp))
        idx_list.append(idx_f[o : o + size].astype(np.int64).reshape(shp))
        o += size
    pat = SparsityPattern(idx_list, n)
    pat.idx_f = np.array(idx_f, copy=True)
    if pats is None:
        pats = _CACHE[key] = []
    pats.insert(0, pat)
    del pats[8:]
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return pat


def _pattern(idx_list: list[np.ndarray], n: int) -> SparsityPattern:
    shapes = tuple(tuple(i.shape) for i in idx_list)
    idx_f = np.concatenate(
        [np.asarray(i, np.float64).reshape(-1) for i in idx_list] + [np.zeros(0)]
    )
    return _pattern_flat(idx_f, shapes, n)


def assemble_csc(idx_list, blocks_list, diag, n) -> sp.csc_matrix:
    """Host helper (tests, debugging): the full symmetric matrix the solver factorises."""
    idx_list = [np.asarray(i) for i in idx_list]
    pat = _pattern(idx_list, n)
    flat = np.concatenate(
        [np.asarray(b, np.float64).reshape(-1) for b in blocks_list]
        + [np.asarray(diag, np.float64)]
    )
    U = pat.matrix(flat)
    return (U + sp.triu(U, 1).T).tocsc()


def _solve_cholmod(pat, A, rhs):
    """CHOLMOD through cvxopt: symbolic analysis (AMD ordering, supernodes) once per pattern,
    numeric factorisation per call. Raises ArithmeticError when A is not positive definite."""
    if pat.cvx is None:
        cols = np.repeat(np.arange(pat.n), np.diff(pat.indptr))
        M = _cvxopt.spmatrix(
            1.0, _cvxopt.matrix(pat.indices.astype(np.int64)), _cvxopt.matrix(cols), (pat.n, pat.n)
        )
        pat.cvx = (M, _cholmod.symbolic(M, uplo="U"))
    M, Fac = pat.cvx
    # V is stored in CSC order (by column, then row): the order of A.data
    M.V = _cvxopt.matrix(A.data)
    _cholmod.numeric(M, Fac)
    B = _cvxopt.matrix(rhs)
    _cholmod.solve(Fac, B)
    return np.asarray(B).reshape(-1)


def _auto(pat) -> str:
    """The backend "auto" picks for a pattern: CHOLMOD (supernodal) for 6 x 6 blocks (SE(3)),
    where QDLDL's scalar factorisation was the bottleneck (sphere2500: 0.16-0.24 s per numeric
    factorisation against 1.1-1.4 s, same machine and load); QDLDL elsewhere (2D systems factor
    in milliseconds either way, and QDLDL's results there are the ones every 2D test was
    written against)."""
    if pat.block == 6 and _cholmod is not None:
        return "cvxopt"
    return "qdldl" if _qdldl is not None else "splu"


def _solve_one(backend, pat, vals, rhs):
    """Factorise the pattern's matrix with values ``vals`` (blocks then diagonal) and solve."""
    A = pat.matrix(vals.astype(np.float64))
    rhs = rhs.astype(np.float64)
    n = pat.n
    if backend == "cvxopt":
        try:
            return _solve_cholmod(pat, A, rhs)
        except ArithmeticError:
            # not positive definite to CHOLMOD's Cholesky (e.g. undamped GN on a graph with
            # information up to 1e12): QDLDL's LDL^T tries the same system, as before
            if _qdldl is None:
                return np.full(n, np.nan)
            backend = "qdldl"
    try:
        if backend == "qdldl":
            if pat.solver is None:
                pat.solver = _qdldl.Solver(A, upper=True)
            else:
                pat.solver.update(A, upper=True)
            x = pat.solver.solve(rhs)
        else:
            full = (A + sp.triu(A, 1).T).tocsc()
            # COLAMD: far less fill than MMD_AT_PLUS_A on pose graphs (benchmarks/NOTES.md)
            x = sp.linalg.splu(full, permc_spec="COLAMD").solve(rhs)
    except Exception:  # singular / not factorisable: report through NaN, the solver flags it
        pat.solver = None
        x = np.full(n, np.nan)
    return x


# "auto" solves systems up to this size densely inside XLA: below it a dense Cholesky costs less
# than the sparse path's host round trip (benchmarks/NOTES.md)
DENSE_MAX_UNKNOWNS = 320


def dense_solve(idx_list, blocks_list, diag, rhs):
    """The same system as :func:`sparse_solve`, assembled densely and Cholesky-solved in XLA.

    For small graphs (a few hundred unknowns) the host round trip of the sparse path costs more
    than the factorisation itself: GTSAM solves the toy graphs in microseconds, and a
    ``pure_callback`` per iteration alone is several times that. NaN when not positive definite.
    """
    n = rhs.shape[-1]
    H = jnp.zeros((n, n), rhs.dtype)
    for idx, blk in zip(idx_list, blocks_list, strict=True):
        if idx.shape[0] == 0:
            continue
        H = H.at[idx[:, :, None], idx[:, None, :]].add(blk.astype(rhs.dtype))
    H = H + jnp.diag(diag.astype(rhs.dtype))
    L = jnp.linalg.cholesky(H)
    return jax.scipy.linalg.cho_solve((L, True), rhs)


def sparse_solve(idx_list, blocks_list, diag, rhs, *, backend: str = "auto"):
    """Solve ``(sum of scattered symmetric blocks + diag(diag)) x = rhs`` (jit/vmap-safe).

    Args:
        idx_list: per factor type, (F, m) int arrays of the global scalar indices of the
            variables each factor touches.
        blocks_list: per factor type, (F, m, m) symmetric blocks (only the upper triangle is used).
        diag: (n,) added to the diagonal (damping; 1 for padded variables).
        rhs: (n,) right-hand side.
        backend: ``"cvxopt"`` (CHOLMOD), ``"qdldl"``, ``"splu"``, ``"dense"`` (in XLA, see
            :func:`dense_solve`) or ``"auto"`` (dense up to ``DENSE_MAX_UNKNOWNS`` unknowns, else
            CHOLMOD for 6 x 6 pose blocks and QDLDL otherwise, see ``_auto``).

    Returns:
        (n,) solution in ``rhs.dtype``; all NaN when the matrix could not be factorised.
    """
    if backend == "dense" or (backend == "auto" and rhs.shape[-1] <= DENSE_MAX_UNKNOWNS):
        return dense_solve(idx_list, blocks_list, diag, rhs)
    if backend not in (*available_backends(), "auto"):
        raise ConfigError(f"linear solver {backend!r} not available; have {available_backends()}")
    n = rhs.shape[-1]
    dtype = rhs.dtype
    # one operand: each pure_callback operand has a fixed conversion cost per call, more than a
    # small graph's factorisation; indices travel as floats (exact below 2^24 even in float32,
    # and n is far below that)
    shapes = tuple(tuple(i.shape) for i in idx_list)
    n_idx = sum(int(np.prod(s_)) for s_ in shapes)
    parts = (
        [i.reshape(-1).astype(dtype) for i in idx_list]
        + [b.reshape(-1).astype(dtype) for b in blocks_list]
        + [diag.astype(dtype).reshape(-1), rhs.reshape(-1)]
    )
    # written part by part into one buffer (in-place updates): one concatenate lets XLA fuse the
    # blocks' producers into a select-per-element loop far slower than these copies
    flat = jnp.zeros((sum(p.shape[0] for p in parts),), dtype)
    o = 0
    for part in parts:
        flat = jax.lax.dynamic_update_slice(flat, part, (o,))
        o += part.shape[0]

    def host(packed):
        packed = np.asarray(packed)
        batch = packed.shape[:-1]
        rows = packed.reshape(-1, packed.shape[-1])
        out = np.empty((rows.shape[0], n), dtype=np.float64)
        for k in range(rows.shape[0]):
            row = rows[k]
            pat = _pattern_flat(row[:n_idx], shapes, n)
            out[k] = _solve_one(
                _auto(pat) if backend == "auto" else backend, pat, row[n_idx:-n], row[-n:]
            )
        return out.reshape(batch + (n,)).astype(dtype)

    shape = jax.ShapeDtypeStruct(rhs.shape, dtype)
    return jax.pure_callback(host, shape, flat, vmap_method="expand_dims")
