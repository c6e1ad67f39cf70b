"""Potential flow around triangle meshes: source panels and point elements.

Pure numpy/scipy, no I/O of its own; compiled.py holds numba twins of the
per-step hot paths (numba keeps their machine code in its cache). Fluid
convention throughout: a positive source pushes flow away from itself.
"""

from .common import COINCIDENT_SQ, FOUR_PI, VERTICAL_SINE
from .elements import ground_images, point_source_normal_influence, point_source_velocity
from .kernel import (FAR_FIELD_FACTOR, QUADRATURE_FACTOR, Panels, induced_velocity, panel_velocity,
                     panel_velocity_exact, source_triangle_velocity)
from .solver import GROUND_TOLERANCE, PanelSolver, ground_faces

__all__ = [
    "COINCIDENT_SQ",
    "FAR_FIELD_FACTOR",
    "FOUR_PI",
    "GROUND_TOLERANCE",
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
