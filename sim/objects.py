"""Object sets: what an object is to the simulator, the renderer and the data writer.

An :class:`ObjectSpec` names one rigid object: a textured visual mesh, a collision mesh (a
convex decomposition) in the same frame, the scale that turns mesh units into metres, and the
physical / annotation facts (mass, BOP object id, ADD-S symmetry, the transform to the
YCB-Video model frame).  Every other module works on ``ObjectSpec`` lists and never on folder
layouts.

Sources (see :func:`load_objects`):
- a folder in the official YCB layout (``<id>/google_16k/textured.obj`` ...), with an optional
  ``objects.json`` (mass, ``ycbv_obj_id``, ``symmetric_for_adds``, ``T_g16k_to_ycbv``);
- any folder of OBJ/PLY meshes (``units`` option);
- ``"procedural"``: a built-in set generated on first use (no download).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.errors import UserError


class ObjectSetError(UserError):
    """An object folder or mesh is unusable; the message names the file."""


@dataclass(frozen=True)
class ObjectSpec:
    name: str                       # e.g. "002_master_chef_can"
    obj_id: int                     # BOP object id (YCB-Video id when objects.json gives one)
    mesh_path: Path                 # textured visual mesh (OBJ with MTL+texture, or PLY)
    collision_path: Path            # convex decomposition, same frame and units as mesh_path
    scale: float = 1.0              # mesh units -> metres
    mass: float = 0.2               # kg
    symmetric: bool = False         # treated as symmetric under ADD-S
    T_to_ycbv: tuple[float, ...] | None = None  # 16 floats, row-major, metres: v_ycbv = T v_mesh

    def transform_to_ycbv(self) -> np.ndarray | None:
        """(4, 4) float64 transform from the mesh frame to the YCB-Video frame, or None."""
        return None if self.T_to_ycbv is None else np.asarray(self.T_to_ycbv, float).reshape(4, 4)
