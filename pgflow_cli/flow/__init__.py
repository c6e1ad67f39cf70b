"""Potential flow around triangle meshes: source panels and point elements.

Pure numpy/scipy numerics; imports nothing of pgflow's outside this package.
Fluid convention throughout: a positive source pushes flow away from itself.

* kernel -- Panels, the exact triangle-source kernel and its tiered far
  field, the panel method's influence matrix;
* elements -- point sources and sinks, ground images;
* solver -- PanelSolver: assemble, factorize once, solve many onsets (dense);
* hierarchical -- HierarchicalSolver: the same without a dense matrix (nested
  low-rank updates), and its float32 per-step inverse;
* blocks -- the other per-step form, A^-T in blocks (dense per building,
  low-rank between them), for scenes of several small buildings;
* batched -- the float32 per-step fast path (point influences, panel field)
  for many vehicles at once;
* compiled, compiled_guidance -- numba twins of the per-step hot paths for a
  few vehicles (numba keeps their machine code in its cache), imported only
  through jit, which reads the PGFLOW_JIT switch;
* common -- constants and helpers the others share (FOUR_PI among them).
"""

from .common import COINCIDENT_SQ, FOUR_PI, VERTICAL_SINE
from .elements import ground_images, point_source_normal_influence, point_source_velocity
from .kernel import (FAR_FIELD_FACTOR, QUADRATURE_FACTOR, Panels, induced_velocity, panel_velocity,
                     panel_velocity_exact, source_triangle_velocity)
from .hierarchical import HierarchicalSolver
from .solver import GROUND_TOLERANCE, PanelSolver, ground_faces

__all__ = [
    "COINCIDENT_SQ",
    "FAR_FIELD_FACTOR",
    "FOUR_PI",
    "GROUND_TOLERANCE",
    "HierarchicalSolver",
    "QUADRATURE_FACTOR",
    "VERTICAL_SINE",
    "PanelSolver",
    "Panels",
    "ground_faces",
    "ground_images",
    "induced_velocity",
    "panel_velocity",
    "panel_velocity_exact",
    "point_source_normal_influence",
    "point_source_velocity",
    "source_triangle_velocity",
]
