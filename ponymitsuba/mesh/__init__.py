"""Instance meshes: I/O, cleaning (pymeshlab), normalisation, the built-in animal.

Knows nothing of Mitsuba.
"""

from ponymitsuba.mesh.types import TriMesh

__all__ = ["TriMesh"]
