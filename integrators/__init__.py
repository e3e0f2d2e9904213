"""Mitsuba integrators of ponymitsuba, one a file, registered by name on import.

Importing this package activates the chosen Mitsuba variant (see
`ponymitsuba.backend`) because integrators are variant-specific.

========================  ==================================================
name                      what it renders
========================  ==================================================
ponymitsuba_silhouette    soft mask, silhouette derivative only
ponymitsuba_shading       mask (alpha) + Lambertian colour, one pass
========================  ==================================================

The physically based option uses Mitsuba's own ``prb_projective`` /
``direct_projective`` (see `ponymitsuba.scenes.builder`).
"""

from ponymitsuba.backend import mitsuba as _mitsuba

_mitsuba()

from ponymitsuba.integrators import shading, silhouette  # noqa: E402  (registers)

__all__ = ["silhouette", "shading"]
