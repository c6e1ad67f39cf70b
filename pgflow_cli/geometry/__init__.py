"""Buildings -> watertight triangle meshes in world ENU metres, and distances to them.

- :mod:`~pgflow_cli.geometry.shapes`: one entry per building shape (coarse
  solid, thickness, growth, validation, the passage through it) and the primitives :func:`box` ... :func:`torus`;
- :mod:`~pgflow_cli.geometry.remesh` (with :mod:`~pgflow_cli.geometry.triangulate`):
  facet remeshing and edge refinement to the panel size;
- :mod:`~pgflow_cli.geometry.files`: mesh files (STL/OBJ/PLY/GLB) as solids;
- :mod:`~pgflow_cli.geometry.solid`: what a valid solid is, and boolean unions;
- :mod:`~pgflow_cli.geometry.scene`: a scenario's buildings placed, grown and
  fused in the world (:func:`scene_meshes`);
- :mod:`~pgflow_cli.geometry.clearance`: every distance from points to the buildings.
"""

from pgflow_cli.geometry.clearance import (ClearanceField, ClearanceFn, HullBounds, NearClearance, box_distance,
                                           building_clearance, clearance, inside_box, signed_box_distance)
from pgflow_cli.geometry.files import MESH_SUFFIXES, load_mesh_file
from pgflow_cli.geometry.remesh import refine, remesh
from pgflow_cli.geometry.scene import BuildingMesh, building_mesh, scene_meshes
from pgflow_cli.geometry.shapes import SHAPES, Shape, box, cylinder, gate, grown, min_thickness, prism, torus, tunnel
from pgflow_cli.geometry.solid import GeometryError

__all__ = ["BuildingMesh", "ClearanceField", "ClearanceFn", "GeometryError", "HullBounds", "MESH_SUFFIXES",
           "NearClearance", "SHAPES", "Shape", "box", "box_distance", "building_clearance", "building_mesh", "clearance", "cylinder", "gate", "grown", "inside_box",
           "load_mesh_file", "min_thickness", "prism", "refine", "remesh", "scene_meshes", "signed_box_distance",
           "torus", "tunnel"]
