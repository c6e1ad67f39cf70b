"""The source-panel solver: assemble once, factorize once, solve many onsets.

For panels i with centroids c_i and outward normals n_i, the densities sigma
that make the normal flow vanish at every centroid solve A sigma = RHS with

    a_ij = v_j(c_i) . n_i  (a_ii = +1/2, the outside limit),  RHS_i = -onset(c_i) . n_i,

v_j being the unit-density velocity of panel j (flow.kernel, whose
panel_normal_influence builds the a_ij). A depends only on the geometry, so
it is LU-factorized once and every onset (one per vehicle) is solved against
the same factors in one multi-right-hand-side call.

With ``ground=True`` the plane z = 0 is a wall by the method of images: every
panel has a mirror image about z = 0 carrying the same density. Panels lying
on z = 0 (the base of a building standing on the ground) are dropped: each
coincides with its own image, the pair would be a doubled sheet inside the
closed body formed by the building and its image, and the wall already does
their job. Geometry below z = 0 is refused (it would overlap its image).
The onset must itself be symmetric about z = 0 (horizontal free stream,
point elements with their images) for the wall to hold.
"""

from __future__ import annotations

import abc
import logging

import numpy as np
import scipy.linalg

from .kernel import FAR_FIELD_FACTOR, Panels, exact_kernel, induced_velocity, panel_normal_influence

log = logging.getLogger(__name__)

#: Heights within this fraction of the scene size of z = 0 count as on the
#: ground (round-off of meshes built in metres, far below any panel size).
GROUND_TOLERANCE = 1e-9


def ground_faces(triangles: np.ndarray) -> np.ndarray:
    """(n,) bool: the triangles (n, 3, 3) lying on z = 0, which the ground as a wall replaces.

    Raises ValueError for geometry below z = 0 (it would overlap its image).
    """
    tol = GROUND_TOLERANCE * max(1.0, float(np.abs(triangles).max(initial=0.0)))
    if len(triangles) and triangles[..., 2].min() < -tol:
        raise ValueError(f"geometry reaches z = {triangles[..., 2].min():.6g} m below the ground "
                         "(z = 0), which is a wall when the ground is on")
    return np.all(np.abs(triangles[..., 2]) <= tol, axis=1)


class PanelGeometry(abc.ABC):
    """The panels a solver solves for, and their flow: what PanelSolver and flow.hierarchical's solver share.

    triangles : (n, 3, 3) float, every building's triangles (m), vertices
        counter-clockwise seen from outside; each building watertight and
        outward, no two overlapping.
    ground : make z = 0 a wall (method of images); panels on z = 0 are dropped.
    far_factor : panel radii beyond which a panel acts on a point as a point
        source (flow.kernel.FAR_FIELD_FACTOR; between QUADRATURE_FACTOR and
        it, as three Gauss-point sources: <= 0.5 % per panel either way);
        None for the exact kernel everywhere (slower to assemble).

    Attributes: triangles (n, 3, 3), centroids (n, 3), normals (n, 3),
    areas (n,) of the panels solved for (ground faces excluded, images
    excluded); dropped (int) ground faces removed. A subclass gives
    :meth:`solve_rhs`.
    """

    def __init__(self, triangles: np.ndarray, *, ground: bool = False,
                 far_factor: float | None = FAR_FIELD_FACTOR):
        tri = np.asarray(triangles, dtype=float)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3) or len(tri) == 0:
            raise ValueError(f"triangles must have shape (n, 3, 3) with n > 0, got {tri.shape}")
        self.ground = bool(ground)
        self.far_factor = far_factor
        self.dropped = 0
        if self.ground:
            on_ground = ground_faces(tri)
            self.dropped = int(on_ground.sum())
            tri = tri[~on_ground]
            if len(tri) == 0:
                raise ValueError("every triangle lies on the ground (z = 0)")
        self.panels = Panels.from_triangles(tri)
        self.sources = self.panels.concatenate(self.panels.mirrored()) if self.ground else self.panels

    @property
    def triangles(self) -> np.ndarray:
        """(n, 3, 3) float: the panels solved for (images and dropped ground faces excluded)."""
        return self.panels.vertices

    @property
    def centroids(self) -> np.ndarray:
        """(n, 3) float, the collocation points, m."""
        return self.panels.centroids

    @property
    def normals(self) -> np.ndarray:
        """(n, 3) float, outward unit normals."""
        return self.panels.normals

    @property
    def areas(self) -> np.ndarray:
        """(n,) float, m^2."""
        return self.panels.areas

    def __len__(self) -> int:
        return len(self.panels)

    @abc.abstractmethod
    def solve_rhs(self, rhs: np.ndarray) -> np.ndarray:
        """Densities for right-hand sides: rhs (n,) or (k, n) -> sigma (n,) or (k, n), m/s."""

    def solve(self, onset: np.ndarray) -> np.ndarray:
        """Densities that cancel the onset's normal flow at every centroid.

        onset : (n, 3) float, the onset flow at the centroids (m/s), or
            (k, n, 3) float, k onsets (one per vehicle) solved in one call.
        Returns sigma (n,) or (k, n) float, m/s.
        """
        onset = np.asarray(onset, dtype=float)
        n = len(self.panels)
        if onset.shape[-2:] != (n, 3) or onset.ndim not in (2, 3):
            raise ValueError(f"onset must have shape ({n}, 3) or (k, {n}, 3), got {onset.shape}")
        return self.solve_rhs(-np.einsum("...nd,nd->...n", onset, self.normals))

    def _source_sigma(self, sigma: np.ndarray) -> np.ndarray:
        sigma = np.asarray(sigma, dtype=float)
        return np.concatenate([sigma, sigma], axis=-1) if self.ground else sigma

    def velocity(self, points: np.ndarray, sigma: np.ndarray, *,
                 far_factor: float | None | str = "solver") -> np.ndarray:
        """Velocity induced by the panels (and their images) at points.

        points : (m, 3) float, m
        sigma : (n,) float, densities shared by all points, or (m, n) float,
            one density vector per point (each vehicle its own), m/s
        far_factor : "solver" (default) uses the solver's own, so that the
            velocity is consistent with the assembled matrix; a number or None
            (exact) overrides it.
        Returns (m, 3) float, m/s (the onset is not included).
        """
        factor = self.far_factor if far_factor == "solver" else far_factor
        return induced_velocity(points, self.sources, self._source_sigma(sigma), far_factor=factor)

    def surface_velocity(self, sigma: np.ndarray, *,
                         far_factor: float | None | str = "solver") -> np.ndarray:
        """Induced velocity at the centroids on the outside of the panels.

        sigma : (n,) float, m/s. Returns (n, 3) float, m/s: each panel's own
        contribution is its outside limit (normal part +sigma/2).
        """
        sigma = np.asarray(sigma, dtype=float)
        out = self.velocity(self.centroids, sigma, far_factor=far_factor)
        own = exact_kernel(self.centroids.T, *self.panels.layout_at(slice(None))).T  # (n, 3)
        own_normal = np.einsum("nd,nd->n", own, self.normals)
        return out + ((0.5 - own_normal) * sigma)[:, None] * self.normals


class PanelSolver(PanelGeometry):
    """Constant-density triangle source panels around closed outward meshes: the dense matrix, LU-factorized.

    Arguments as :class:`PanelGeometry`'s. Attribute matrix (n, n): A.
    """

    def __init__(self, triangles: np.ndarray, *, ground: bool = False,
                 far_factor: float | None = FAR_FIELD_FACTOR):
        super().__init__(triangles, ground=ground, far_factor=far_factor)
        n = len(self.panels)
        # the images' columns are added to the panels' own as they come: two n x n arrays at most, not three
        matrix = panel_normal_influence(self.panels, self.panels, far_factor)
        matrix[np.arange(n), np.arange(n)] = 0.5
        if self.ground:
            matrix += panel_normal_influence(self.panels, self.panels.mirrored(), far_factor)
        self.matrix = matrix
        self._lu = scipy.linalg.lu_factor(matrix, check_finite=False)
        self._inverse_t: np.ndarray | None = None
        log.debug("panel solver: %d panels (%d ground faces dropped), images %s", n, self.dropped,
                  "on" if self.ground else "off")

    def solve_rhs(self, rhs: np.ndarray) -> np.ndarray:
        """Densities for right-hand sides: rhs (n,) or (k, n) -> sigma (n,) or (k, n), m/s."""
        rhs = np.asarray(rhs, dtype=float)
        n = len(self.panels)
        if rhs.shape[-1] != n or rhs.ndim not in (1, 2):
            raise ValueError(f"rhs must have shape ({n},) or (k, {n}), got {rhs.shape}")
        return scipy.linalg.lu_solve(self._lu, rhs.T, check_finite=False).T

    def inverse_transpose(self) -> np.ndarray:
        """(n, n) float, C-contiguous A^-T, from the LU factors (computed once, cached).

        ``rhs @ solver.inverse_transpose()`` solves many right-hand sides (k, n)
        as one matrix product: a little faster per step than the triangular
        solves, and as accurate (cond(A) is of order 1 to 10 for valid meshes).
        """
        if self._inverse_t is None:
            n = len(self.panels)
            self._inverse_t = np.ascontiguousarray(
                scipy.linalg.lu_solve(self._lu, np.eye(n), trans=1, check_finite=False))
        return self._inverse_t
