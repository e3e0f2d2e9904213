"""Mitsuba integrators of ponymitsuba, one a file, registered by name on import.

Importing this package activates the chosen Mitsuba variant (see
`ponymitsuba.backend`) because integrators are variant-specific.

========================  ==================================================
name                      what it renders
========================  ==================================================
ponymitsuba_silhouette    soft mask, silhouette derivative only
ponymitsuba_shading       mask (alpha) + Lambertian colour, one pass
========================  ==================================================

`batched` is not a registered integrator: it traces every frame of a clip
in one wavefront with the same shading model and silhouette estimator (the
bridge's fast path); the registered integrators are its reference. The
physically based option uses Mitsuba's own ``prb_projective`` /
``direct_projective`` (see `ponymitsuba.scenes.pbr`).
"""

from ponymitsuba.backend import mitsuba as _mitsuba

_mitsuba()

from ponymitsuba.integrators import shading, silhouette  # noqa: E402  (registers)

__all__ = ["silhouette", "shading"]
