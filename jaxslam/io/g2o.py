"""g2o and legacy TORO pose-graph files: validated reading and writing (host side).

Records read (one per line, whitespace separated):

=================  ===================================================================
``VERTEX_SE2``     ``id x y theta``
``EDGE_SE2``       ``i j dx dy dtheta`` + 6 information entries, upper triangle, (x, y, theta)
``VERTEX_SE3:QUAT`` ``id x y z qx qy qz qw``
``EDGE_SE3:QUAT``  ``i j x y z qx qy qz qw`` + 21 information entries, upper triangle, in g2o's
                   (translation, rotation) order. GTSAM reorders this to (rotation, translation);
                   we keep (t, R), which is the tangent order of jaxlie's ``SE3.log``.
``VERTEX_XY``      ``id x y`` (2D landmark)
``EDGE_SE2_XY``    ``pose_id landmark_id dx dy`` + 3 information entries (landmark in the pose frame)
``VERTEX2``        TORO 2D vertex, as ``VERTEX_SE2``
``EDGE2``          TORO 2D edge ``i j dx dy dtheta`` + 6 noise entries (see ``toro_noise``)
``VERTEX3``        TORO 3D vertex ``id x y z roll pitch yaw`` (R = Rz(yaw) Ry(pitch) Rx(roll))
``EDGE3``          TORO 3D edge ``i j x y z roll pitch yaw`` + 21 information entries in
                   (t, R) order; or 9 tokens with no information (needs ``default_information``)
``EQUIV``, ``FIX``  accepted and counted in :attr:`G2OData.skipped` (``FIX`` ids are also listed
                   in :attr:`G2OData.fixed`); nothing else is silently ignored.
=================  ===================================================================

Conventions of the returned arrays (all NumPy, float64):

- 2D poses ``[x, y, theta]`` (metres, radians), 3D poses ``[x, y, z, qx, qy, qz, qw]`` (the
  quaternion normalised), rows in increasing vertex id.
- Information matrices are symmetric positive definite, in the tangent order of jaxlie's ``log``:
  (x, y, theta) in 2D and (tx, ty, tz, rx, ry, rz) in 3D.
- Edge-only files (no vertex records) get initial values by chaining the edges in file order,
  as GTSAM's 2D reader does (the first pose of a chain is the identity). We do it in 3D too (GTSAM's
  ``load3D`` does not), and when only the second end of an edge is known the first is set from it
  by the inverse measurement.

TORO ``EDGE2`` noise: ``toro_noise="auto"`` follows GTSAM's ``load2D`` (NoiseFormatAUTO) so results
compare with GTSAM: the pattern ``a 0 b c 0 0`` is a *covariance* in TORO order
(xx xy yy tt xt yt), the pattern ``a 0 0 b 0 c`` a *covariance* in g2o order (xx xy xt yy yt tt);
any other pattern raises unless ``toro_noise`` is ``"information"`` (the TORO definition:
information in TORO order) or ``"covariance"`` (covariance in TORO order).

Malformed input raises :class:`~jaxslam.errors.DataFormatError` with the file and line: unknown
tag, wrong token count, non-numeric or non-finite value, information that is not positive
definite, an edge to an unknown vertex (in a file that has vertex records), a duplicate vertex,
a zero quaternion, or a file with no edges.

Information that is not positive definite is an error by default. Some public benchmark files
carry such edges (GTSAM's loader factors them without checking); ``on_bad_information`` then
chooses ``"nearest"`` (the nearest symmetric matrix, in Frobenius norm, whose eigenvalues are at
least ``PD_FLOOR_REL`` times its largest |eigenvalue|: the eigenvalues are clipped, Higham 1988,
"Computing a nearest symmetric positive semidefinite matrix") or ``"drop"`` (the edge is left out;
chained initial values still use it). Every edge so handled is listed in
:attr:`G2OData.bad_information`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxslam.errors import DataFormatError
from jaxslam.io._text import iter_lines, parse_floats
from jaxslam.io.atomic import write_text_atomic

__all__ = [
    "G2OData",
    "BadInformation",
    "nearest_pd",
    "PD_FLOOR_REL",
    "read_g2o",
    "write_g2o",
    "upper_to_sym",
    "sym_to_upper",
    "load_posegraph",
]


PD_FLOOR_REL = 1e-9  # "nearest": smallest eigenvalue kept, relative to the largest |eigenvalue|
_BAD_POLICIES = ("error", "nearest", "drop")


class BadInformation(NamedTuple):
    """An edge whose information matrix was not positive definite, and what was done with it.

    Attributes:
        line: 1-based line of the record in the file.
        tag: the record tag (``EDGE_SE3:QUAT``, ...).
        vertex_i, vertex_j: the vertex ids the edge joins (pose id, landmark id for
            ``EDGE_SE2_XY``).
        action: ``"nearest"`` (repaired) or ``"drop"`` (left out).
        min_eigenvalue: smallest eigenvalue of the matrix as read.
        change_frobenius: Frobenius norm of (repaired - read); 0 for dropped edges.
    """

    line: int
    tag: str
    vertex_i: int
    vertex_j: int
    action: str
    min_eigenvalue: float
    change_frobenius: float

    def as_dict(self) -> dict:
        return self._asdict()


def nearest_pd(m: np.ndarray, floor_rel: float = PD_FLOOR_REL) -> np.ndarray:
    """Nearest symmetric matrix (Frobenius norm) with eigenvalues >= ``floor_rel * max|eig|``.

    The symmetric part of ``m`` is decomposed and its eigenvalues are clipped from below: for a
    symmetric matrix this is the Frobenius-nearest one in the set (Higham 1988).
    """
    a = 0.5 * (m + m.T)
    w, v = np.linalg.eigh(a)
    scale = float(np.max(np.abs(w)))
    floor = floor_rel * scale if scale > 0 else 1.0
    out = (v * np.maximum(w, floor)) @ v.T
    return 0.5 * (out + out.T)


@dataclass
class G2OData:
    """A pose graph as read from a g2o/TORO file (host-side NumPy arrays).

    Attributes:
        dim: 2 or 3.
        ids: (N,) vertex ids, increasing; row k of ``poses`` is vertex ``ids[k]``.
        poses: (N, 3) ``[x, y, theta]`` or (N, 7) ``[x, y, z, qx, qy, qz, qw]``.
        edge_i, edge_j: (E,) row indices into ``poses`` of the two ends of each edge.
        edge_meas: (E, 3) or (E, 7): pose of j in i's frame, same layout as ``poses``.
        edge_info: (E, d, d) information, tangent order (see module docstring).
        landmark_ids: (L,) ids of ``VERTEX_XY`` landmarks.
        landmarks: (L, 2) landmark positions (metres, world frame).
        lm_pose, lm_landmark: (K,) row indices of pose and landmark of each ``EDGE_SE2_XY``.
        lm_meas: (K, 2) landmark position in the pose frame (metres).
        lm_info: (K, 2, 2) information.
        has_vertices: whether the file held pose vertex records (else they were chained).
        fixed: ids named by ``FIX`` records.
        skipped: counts of records that were accepted but not used (``EQUIV``, ``FIX``).
        path: the file read.
        bad_information: the edges whose information was not positive definite and was
            repaired or dropped (``on_bad_information``), in file order.
    """

    dim: int
    ids: np.ndarray
    poses: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    edge_meas: np.ndarray
    edge_info: np.ndarray
    landmark_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    landmarks: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    lm_pose: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    lm_landmark: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    lm_meas: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    lm_info: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    has_vertices: bool = True
    fixed: tuple[int, ...] = ()
    skipped: dict[str, int] = field(default_factory=dict)
    path: str | None = None
    bad_information: tuple[BadInformation, ...] = ()

    @property
    def repaired_edges(self) -> int:
        return sum(b.action == "nearest" for b in self.bad_information)

    @property
    def dropped_edges(self) -> int:
        return sum(b.action == "drop" for b in self.bad_information)

    @property
    def num_poses(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_i.shape[0])

    @property
    def tangent_dim(self) -> int:
        return 3 if self.dim == 2 else 6


def upper_to_sym(vals, n: int) -> np.ndarray:
    """Symmetric (n, n) matrix from its upper triangle in row-major order."""
    m = np.zeros((n, n))
    iu = np.triu_indices(n)
    m[iu] = vals
    m = m + m.T - np.diag(np.diag(m))
    return m


def sym_to_upper(m: np.ndarray) -> np.ndarray:
    """Upper triangle (row-major) of a symmetric matrix."""
    n = m.shape[-1]
    iu = np.triu_indices(n)
    return m[..., iu[0], iu[1]]


def _quat_norm(q, path, line):
    n = math.sqrt(sum(v * v for v in q))
    if n < 1e-9:
        raise DataFormatError(path, line, "quaternion has zero norm")
    if abs(n - 1.0) > 1e-2:
        raise DataFormatError(path, line, f"quaternion norm {n:.6g} is not 1")
    return [v / n for v in q]


def _rpy_to_quat(roll, pitch, yaw):
    """Quaternion (x, y, z, w) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    y = cy * sp * cr + sy * cp * sr
    z = sy * cp * cr - cy * sp * sr
    return [x, y, z, w]


def _toro2_noise(v, mode, path, line):
    """3x3 information (x, y, theta) from the 6 noise numbers of an EDGE2 record."""
    v1, v2, v3, v4, v5, v6 = v
    toro = np.array([[v1, v2, v5], [v2, v3, v6], [v5, v6, v4]])
    g2o = np.array([[v1, v2, v3], [v2, v4, v5], [v3, v5, v6]])
    if mode == "auto":
        if v1 != 0 and v2 == 0 and v3 != 0 and v4 != 0 and v5 == 0 and v6 == 0:
            cov = toro
        elif v1 != 0 and v2 == 0 and v3 == 0 and v4 != 0 and v5 == 0 and v6 != 0:
            cov = g2o
        else:
            raise DataFormatError(
                path,
                line,
                "EDGE2 noise layout not recognised (as GTSAM's NoiseFormatAUTO); pass "
                "toro_noise='information' or 'covariance'",
            )
        return _inv_pd(cov, path, line, "covariance")
    if mode == "covariance":
        return _inv_pd(toro, path, line, "covariance")
    return toro


def _inv_pd(c, path, line, what):
    try:
        L = np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise DataFormatError(path, line, f"{what} matrix is not positive definite") from None
    Li = np.linalg.inv(L)
    return Li.T @ Li


_TOKENS = {
    "VERTEX_SE2": 5,
    "VERTEX2": 5,
    "EDGE_SE2": 12,
    "EDGE2": 12,
    "VERTEX_SE3:QUAT": 9,
    "EDGE_SE3:QUAT": 31,
    "VERTEX3": 8,
    "EDGE3": (9, 30),
    "VERTEX_XY": 4,
    "EDGE_SE2_XY": 8,
    "EQUIV": 3,
    "FIX": None,
}


def read_g2o(
    path: str | Path,
    *,
    toro_noise: str = "auto",
    default_information: np.ndarray | None = None,
    on_bad_information: str = "error",
) -> G2OData:
    """Read a g2o or TORO pose-graph file.

    Args:
        path: the file (``.gz`` is read transparently).
        toro_noise: how to read the noise of TORO ``EDGE2`` records: ``"auto"`` (GTSAM's
            guess), ``"information"`` or ``"covariance"`` (both in TORO order).
        default_information: information matrix (d, d) to use for edges that carry none
            (``EDGE3`` with 9 tokens, e.g. GTSAM's ``sphere_smallnoise.graph``). Without it such
            a file raises. ``np.eye(6)`` is the usual explicit choice.
        on_bad_information: an information matrix that is finite but not positive definite:
            ``"error"`` (raise), ``"nearest"`` (replace it by :func:`nearest_pd`) or ``"drop"``
            (leave the edge out). Handled edges are listed in ``bad_information``.

    Returns:
        A :class:`G2OData`.

    Raises:
        DataFormatError: malformed input, with file and line (see module docstring).
    """
    if toro_noise not in ("auto", "information", "covariance"):
        raise DataFormatError(
            path, None, f"toro_noise must be auto|information|covariance, got {toro_noise!r}"
        )
    if on_bad_information not in _BAD_POLICIES:
        raise DataFormatError(
            path,
            None,
            f"on_bad_information must be error|nearest|drop, got {on_bad_information!r}",
        )
    if default_information is not None:
        default_information = np.asarray(default_information, dtype=np.float64)
    reader = _Records(Path(path), toro_noise, default_information, on_bad_information)
    for line, s in iter_lines(reader.path):
        reader.record(line, s.split())
    return reader.finish()


class _Records:
    """The records of one g2o / TORO file as they are read; :meth:`finish` checks the references
    between them and builds the :class:`G2OData`."""

    def __init__(self, path: Path, toro_noise: str, default_information, on_bad_information):
        self.path = path
        self.toro_noise = toro_noise
        self.default_information = default_information
        self.policy = on_bad_information
        self.bad: list[BadInformation] = []
        self.dropped_lines: set[int] = set()
        self.verts: dict[int, list[float]] = {}
        self.lms: dict[int, list[float]] = {}
        self.edges: list[tuple[int, int, list[float], np.ndarray, int]] = []
        self.lm_edges: list[tuple[int, int, list[float], np.ndarray, int]] = []
        self.dims: set[int] = set()
        self.fixed: list[int] = []
        self.skipped: dict[str, int] = {}

    # ------------------------------------------------------------------ one record

    def ids(self, tok, line, n):
        out = []
        for t in tok[1 : 1 + n]:
            try:
                out.append(int(t))
            except ValueError:
                raise DataFormatError(
                    self.path, line, f"vertex id is not an integer: {t!r}"
                ) from None
        return out

    def dim(self, d, line):
        self.dims.add(d)
        if len(self.dims) > 1:
            raise DataFormatError(self.path, line, "file mixes 2D and 3D records")

    def record(self, line: int, tok: list[str]) -> None:
        tag = tok[0]
        if tag not in _TOKENS:
            raise DataFormatError(self.path, line, f"unknown record tag {tag!r}")
        want = _TOKENS[tag]
        if want is not None:
            ok = len(tok) in want if isinstance(want, tuple) else len(tok) == want
            if not ok:
                raise DataFormatError(
                    self.path, line, f"{tag} needs {want} tokens, found {len(tok)}"
                )
        if tag in ("FIX", "EQUIV"):
            ids = self.ids(tok, line, len(tok) - 1 if tag == "FIX" else 2)
            if tag == "FIX":
                self.fixed.extend(ids)
            self.skipped[tag] = self.skipped.get(tag, 0) + 1
        elif tag.startswith("VERTEX"):
            self.vertex(tag, tok, line)
        else:
            self.edge(tag, tok, line)

    def vertex(self, tag: str, tok: list[str], line: int) -> None:
        (vid,) = self.ids(tok, line, 1)
        vals = parse_floats(tok[2:], self.path, line)
        if vid in self.verts or vid in self.lms:
            raise DataFormatError(self.path, line, f"duplicate vertex id {vid}")
        if tag == "VERTEX_XY":
            self.dim(2, line)
            self.lms[vid] = vals
            return
        if tag in ("VERTEX_SE2", "VERTEX2"):
            self.dim(2, line)
        elif tag == "VERTEX_SE3:QUAT":
            self.dim(3, line)
            vals = vals[:3] + _quat_norm(vals[3:], self.path, line)
        else:  # VERTEX3: roll, pitch, yaw
            self.dim(3, line)
            vals = vals[:3] + _rpy_to_quat(*vals[3:])
        self.verts[vid] = vals

    def measurement(self, tag: str, vals: list[float], line: int):
        """(measurement, information) of an edge record."""
        if tag in ("EDGE_SE2", "EDGE2"):
            self.dim(2, line)
            meas, noise = vals[:3], vals[3:]
            if tag == "EDGE_SE2":
                return meas, upper_to_sym(noise, 3)
            return meas, _toro2_noise(noise, self.toro_noise, self.path, line)
        if tag == "EDGE_SE3:QUAT":
            self.dim(3, line)
            return vals[:3] + _quat_norm(vals[3:7], self.path, line), upper_to_sym(vals[7:], 6)
        if tag == "EDGE3":
            self.dim(3, line)
            meas = vals[:3] + _rpy_to_quat(*vals[3:6])
            if len(vals) > 6:
                return meas, upper_to_sym(vals[6:], 6)
            if self.default_information is None:
                raise DataFormatError(
                    self.path,
                    line,
                    "EDGE3 has no information matrix; pass default_information (e.g. np.eye(6))",
                )
            return meas, self.default_information
        self.dim(2, line)  # EDGE_SE2_XY
        return vals[:2], upper_to_sym(vals[2:], 2)

    def screen_information(self, info, tag: str, a: int, b: int, line: int) -> np.ndarray:
        """A finite information matrix, positive definite or handled by the policy."""
        info = np.asarray(info, dtype=np.float64)
        if not np.all(np.isfinite(info)):
            raise DataFormatError(self.path, line, "information matrix is not finite")
        min_eig = float(np.min(np.linalg.eigvalsh(info)))
        if min_eig > 0:
            return info
        if self.policy == "error":
            raise DataFormatError(
                self.path,
                line,
                f"information matrix is not positive definite (smallest eigenvalue "
                f"{min_eig:.6g}); pass on_bad_information='nearest' or 'drop' to load anyway",
            )
        change = 0.0
        if self.policy == "nearest":
            repaired = nearest_pd(info)
            change = float(np.linalg.norm(repaired - info))
            info = repaired
        else:
            self.dropped_lines.add(line)
        self.bad.append(BadInformation(line, tag, a, b, self.policy, min_eig, change))
        return info

    def edge(self, tag: str, tok: list[str], line: int) -> None:
        a, b = self.ids(tok, line, 2)
        meas, info = self.measurement(tag, parse_floats(tok[3:], self.path, line), line)
        info = self.screen_information(info, tag, a, b, line)
        (self.lm_edges if tag == "EDGE_SE2_XY" else self.edges).append((a, b, meas, info, line))

    # ------------------------------------------------------------------ the whole file

    def check_references(self, dim: int) -> None:
        """Every edge names known vertices (poses chained from the edges when the file has
        none); dropped edges leave after chaining (their measurements still set initial values)."""
        path = self.path
        if self.verts:
            for a, b, _, _, line in self.edges:
                for v in (a, b):
                    if v not in self.verts:
                        raise DataFormatError(path, line, f"edge refers to unknown vertex {v}")
        else:
            self.verts = _chain(self.edges, dim)
        if self.dropped_lines:
            self.edges = [e for e in self.edges if e[4] not in self.dropped_lines]
            self.lm_edges = [e for e in self.lm_edges if e[4] not in self.dropped_lines]
            if not self.edges and not self.lm_edges:
                raise DataFormatError(
                    path, None, "no edge records left after dropping bad information"
                )
        for a, b, _, _, line in self.lm_edges:
            if a not in self.verts:
                raise DataFormatError(path, line, f"landmark edge refers to unknown pose {a}")
            if self.lms and b not in self.lms:
                raise DataFormatError(path, line, f"landmark edge refers to unknown landmark {b}")
        if not self.lms and self.lm_edges:
            self.lms = _init_landmarks(self.lm_edges, self.verts)

    def finish(self) -> G2OData:
        if not self.edges and not self.lm_edges:
            raise DataFormatError(self.path, None, "no edge records")
        dim = self.dims.pop() if self.dims else 2
        has_vertices = len(self.verts) > 0
        self.check_references(dim)
        verts, lms, edges, lm_edges = self.verts, self.lms, self.edges, self.lm_edges
        ids = np.array(sorted(verts), dtype=np.int64)
        row = {int(v): k for k, v in enumerate(ids)}
        E, K = len(edges), len(lm_edges)
        pd, td = (3, 3) if dim == 2 else (7, 6)
        lm_ids = np.array(sorted(lms), dtype=np.int64)
        lrow = {int(v): k for k, v in enumerate(lm_ids)}
        return G2OData(
            dim=dim,
            ids=ids,
            poses=np.array([verts[int(v)] for v in ids], dtype=np.float64),
            edge_i=np.array([row[e[0]] for e in edges], dtype=np.int64),
            edge_j=np.array([row[e[1]] for e in edges], dtype=np.int64),
            edge_meas=np.array([e[2] for e in edges], dtype=np.float64).reshape(E, pd),
            edge_info=np.array([e[3] for e in edges], dtype=np.float64).reshape(E, td, td),
            landmark_ids=lm_ids,
            landmarks=np.array([lms[int(v)] for v in lm_ids], dtype=np.float64).reshape(-1, 2),
            lm_pose=np.array([row[e[0]] for e in lm_edges], dtype=np.int64),
            lm_landmark=np.array([lrow[e[1]] for e in lm_edges], dtype=np.int64),
            lm_meas=np.array([e[2] for e in lm_edges], dtype=np.float64).reshape(K, 2),
            lm_info=np.array([e[3] for e in lm_edges], dtype=np.float64).reshape(K, 2, 2),
            has_vertices=has_vertices,
            fixed=tuple(self.fixed),
            skipped=self.skipped,
            path=str(self.path),
            bad_information=tuple(self.bad),
        )


# ----------------------------------------------------------------------------- chaining helpers


def _compose2(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    th = a[2] + b[2]
    th = (th + math.pi) % (2 * math.pi) - math.pi
    return [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], th]


def _inverse2(a):
    c, s = math.cos(a[2]), math.sin(a[2])
    return [-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]]


def _qmul(q, r):
    x1, y1, z1, w1 = q
    x2, y2, z2, w2 = r
    return [
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ]


def _qrot(q, v):
    p = _qmul(_qmul(q, [v[0], v[1], v[2], 0.0]), [-q[0], -q[1], -q[2], q[3]])
    return p[:3]


def _compose3(a, b):
    t = _qrot(a[3:], b[:3])
    q = _qmul(a[3:], b[3:])
    n = math.sqrt(sum(v * v for v in q))
    return [a[0] + t[0], a[1] + t[1], a[2] + t[2]] + [v / n for v in q]


def _inverse3(a):
    qi = [-a[3], -a[4], -a[5], a[6]]
    t = _qrot(qi, a[:3])
    return [-t[0], -t[1], -t[2]] + qi


def _chain(edges, dim):
    compose, inverse = (_compose2, _inverse2) if dim == 2 else (_compose3, _inverse3)
    ident = [0.0, 0.0, 0.0] if dim == 2 else [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    verts: dict[int, list[float]] = {}
    for a, b, meas, _, _ in edges:
        if a not in verts and b in verts:
            verts[a] = compose(verts[b], inverse(meas))
            continue
        if a not in verts:
            verts[a] = list(ident)
        if b not in verts:
            verts[b] = compose(verts[a], meas)
    return verts


def _init_landmarks(lm_edges, verts):
    out = {}
    for a, b, meas, _, _ in lm_edges:
        if b not in out:
            p = verts[a]
            c, s = math.cos(p[2]), math.sin(p[2])
            out[b] = [p[0] + c * meas[0] - s * meas[1], p[1] + s * meas[0] + c * meas[1]]
    return out


# ----------------------------------------------------------------------------- writing


def _fmt(vals) -> str:
    return " ".join(repr(float(v)) for v in vals)


def write_g2o(path: str | Path, data: G2OData, poses: np.ndarray | None = None) -> Path:
    """Write ``data`` as a g2o file (``VERTEX_SE2``/``EDGE_SE2`` or ``..._SE3:QUAT`` records).

    Args:
        path: output file.
        data: the graph (edges, ids, landmarks).
        poses: optional (N, 3) or (N, 7) poses to write instead of ``data.poses`` (e.g. the
            optimised ones), same layout as :attr:`G2OData.poses`.

    Returns:
        The path written. Values are written with full float64 precision (``repr``).
    """
    path = Path(path)
    P = np.asarray(data.poses if poses is None else poses, dtype=np.float64)
    vtag, etag = (
        ("VERTEX_SE2", "EDGE_SE2") if data.dim == 2 else ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT")
    )
    lines = []
    for vid, p in zip(data.ids, P, strict=True):
        lines.append(f"{vtag} {int(vid)} {_fmt(p)}")
    for vid, p in zip(data.landmark_ids, data.landmarks, strict=True):
        lines.append(f"VERTEX_XY {int(vid)} {_fmt(p)}")
    for i, j, m, info in zip(data.edge_i, data.edge_j, data.edge_meas, data.edge_info, strict=True):
        lines.append(
            f"{etag} {int(data.ids[i])} {int(data.ids[j])} {_fmt(m)} {_fmt(sym_to_upper(info))}"
        )
    for p, lm, m, info in zip(
        data.lm_pose, data.lm_landmark, data.lm_meas, data.lm_info, strict=True
    ):
        lines.append(
            f"EDGE_SE2_XY {int(data.ids[p])} {int(data.landmark_ids[lm])} {_fmt(m)} "
            f"{_fmt(sym_to_upper(info))}"
        )
    for f in data.fixed:
        lines.append(f"FIX {int(f)}")
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


def load_posegraph(
    path: str | Path,
    *,
    anchor_sigma: float | None = 1e-4,
    capacity: tuple[int, int] | None = None,
    dtype=np.float64,
    **kwargs,
):
    """Read a file and build a :class:`jaxslam.posegraph.PoseGraph` (float64 NumPy leaves):
    :func:`read_g2o` then :func:`jaxslam.posegraph.from_g2o`, for callers that want both.

    Args:
        path: g2o or TORO file.
        anchor_sigma: isotropic sigma of a prior on the lowest-id pose at its initial value (the
            GTSAM reference convention); ``None`` adds no prior.
        capacity: minimum padded (nodes, edges) (see ``from_arrays``).
        dtype: float dtype of the graph's leaves.
        **kwargs: passed to :func:`read_g2o`.

    Returns:
        ``(graph, data)``: the padded pose graph and the :class:`G2OData` read.
    """
    # the one composition of a reader and a kernel in io, kept for its callers
    from jaxslam.posegraph.graph import from_g2o

    data = read_g2o(path, **kwargs)
    graph = from_g2o(data, anchor_sigma=anchor_sigma, capacity=capacity, dtype=dtype)
    return graph, data
