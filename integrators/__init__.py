"""Mitsuba integrators of ponymitsuba, one a file, registered by name on import.

Importing this package activates the chosen Mitsuba variant (see
`ponymitsuba.backend`) because integrators are variant-specific.

========================  ==================================================
name                      what it renders
========================  ==================================================
ponymitsuba_silhouette    soft mask, silhouette derivative only
ponymitsuba_shading       mask (alpha) + Lambertian colour, one pass
========================  ==================================================

The physically based option (`ponymitsuba.scenes.pbr`) registers
``ponymitsuba_direct_projective`` and ``ponymitsuba_prb_projective`` on
first use (`pbr_projective`): Mitsuba's own projective integrators with the
sun's direction differentiated.

`batched` is not a registered integrator: it traces every frame of a clip
in one wavefront with the same shading model and silhouette estimator (the
bridge's fast path); the registered integrators are its reference.
"""

from ponymitsuba.backend import mitsuba as _mitsuba

_mitsuba()

from ponymitsuba.integrators import shading, silhouette  # noqa: E402  (registers)

__all__ = ["silhouette", "shading"]
