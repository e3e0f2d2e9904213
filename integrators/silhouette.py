"""Differentiable silhouette (soft mask) integrator, registered as ``ponymitsuba_silhouette``.

Radiance is 1 where the camera ray hits any shape and 0 elsewhere, in every
colour channel and in alpha, so a pixel's value is the covered fraction of
its area: a soft mask in [0, 1]. The interior of a mask has no derivative;
all of it comes from projective sampling of the silhouette, so the
continuous pass is disabled (``sppc = 0``) and only the fixed silhouette
budget is paid for.

.. list-table::
   * - silhouette_samples
     - |int|
     - Silhouette samples per frame for the visibility derivative.
       (Default: 4096)
"""

from __future__ import annotations

import mitsuba as mi

from ponymitsuba.integrators.base import SilhouetteAwareIntegrator


class SilhouetteIntegrator(SilhouetteAwareIntegrator):
    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.sppc = 0  # nothing continuous to differentiate

    def shade(self, scene, si, active):
        return mi.Color3f(1.0)


mi.register_integrator("ponymitsuba_silhouette", lambda props: SilhouetteIntegrator(props))
