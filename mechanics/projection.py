"""Fixed linear operators between nodal P1 fields on a vertex set and quadrature points.

- :func:`p1_at_quadrature`: values of the three P1 hat functions at the reference
  quadrature points, ``(3, n_qp)``.
- :class:`NodalP1`: interpolation of a nodal field (on a sorted vertex subset)
  to the quadrature points of a set of elements, and the lumped P1 L2 projection
  back, ``f_i = int phi_i f dA / int phi_i dA``.

Why lumped P1 and not P2 row-sum lumping: the P2 mass matrix on triangles has
zero row sums at the vertices (the vertex shape functions integrate to zero), so
row-sum lumping divides by zero there; the P1 hat functions are positive, so the
lumped P1 weights are positive and the projection keeps psi >= 0.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def p1_at_quadrature(X: np.ndarray) -> np.ndarray:
    """P1 hat functions of the reference triangle (0,0), (1,0), (0,1) at points ``X (2, Q)``."""
    return np.array([1.0 - X[0] - X[1], X[0], X[1]])


class NodalP1:
    """P1 interpolation / lumped projection for elements ``elements`` of a triangle mesh.

    Parameters
    ----------
    t
        Element connectivity (3, n_elements) (vertex indices).
    elements
        Element subset (n_sub,) the operators act on.
    nodes
        Sorted vertex indices the nodal field lives on; must contain all vertices of
        ``elements``.
    phi
        P1 values at quadrature points (3, Q).
    dx
        Quadrature weights times |det J| of the subset, (n_sub, Q).

    Attributes
    ----------
    local
        (3, n_sub) positions into ``nodes`` of each element's vertices.
    weights
        (N,) ``int phi_i dA`` over the subset (the lumped mass; positive).
    interp
        csr (n_sub*Q, N): nodal -> quadrature values (row e*Q + q).
    project_matrix
        csr (N, n_sub*Q): quadrature values -> lumped projection.
    """

    def __init__(
        self,
        t: np.ndarray,
        elements: np.ndarray,
        nodes: np.ndarray,
        phi: np.ndarray,
        dx: np.ndarray,
    ) -> None:
        n_sub = elements.size
        Q = phi.shape[1]
        N = nodes.size
        self.n_sub, self.n_qp, self.n_nodes = n_sub, Q, N
        self.local = np.searchsorted(nodes, t[:, elements]).astype(np.int64)
        rows = np.arange(n_sub)[:, None] * Q + np.arange(Q)[None, :]  # (n_sub, Q)
        rows = np.broadcast_to(rows[None], (3, n_sub, Q)).ravel()
        cols = np.broadcast_to(self.local[:, :, None], (3, n_sub, Q)).ravel()
        vals = np.broadcast_to(phi[:, None, :], (3, n_sub, Q)).ravel()
        self.interp = sp.csr_matrix((vals, (rows, cols)), shape=(n_sub * Q, N))
        w = np.broadcast_to(phi[:, None, :], (3, n_sub, Q)) * dx[None]
        self.weights = np.bincount(cols, weights=w.ravel(), minlength=N)
        inv_w = np.divide(1.0, self.weights, out=np.zeros(N), where=self.weights > 0)
        self.project_matrix = sp.csr_matrix(
            (w.ravel() * inv_w[cols], (cols, rows)), shape=(N, n_sub * Q)
        )
        # the interpolation element by element, for the call made every coupling
        # iteration (a gather and a small matmul): 3 times faster than the sparse
        # product at paper size, equal to it to round-off
        self._phi = np.ascontiguousarray(phi, dtype=float)  # (3, Q)
        self._localT = np.ascontiguousarray(self.local.T)  # (n_sub, 3)

    def to_quadrature(self, nodal: np.ndarray) -> np.ndarray:
        """Interpolate a nodal field (N,) to quadrature points (n_sub, Q).

        ``interp @ nodal`` computed element by element (the three vertex values of
        each element times the P1 values at its quadrature points).
        """
        nodal = np.asarray(nodal, dtype=float)
        if nodal.shape != (self.n_nodes,):
            return (self.interp @ nodal).reshape(self.n_sub, self.n_qp)  # scipy's checks
        return nodal[self._localT] @ self._phi

    def project(self, values: np.ndarray) -> np.ndarray:
        """Lumped P1 L2 projection of quadrature values (n_sub, Q) to nodes (N,)."""
        return self.project_matrix @ np.asarray(values).ravel()
