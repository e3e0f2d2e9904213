"""Mask plus Lambertian shading in one pass, registered as ``ponymitsuba_shading``.

The shading model of SPEC section 5 (the public code's): radiance =
albedo * (ambient + diffuse * max(0, l . n)) with ``n`` the smooth
(interpolated vertex) shading normal and ``l`` a directional light. The
alpha channel of an ``rgba`` film is the soft mask, with its silhouette
derivative; colour gets both the silhouette and the interior derivative.

Albedo is the mesh attribute ``vertex_albedo`` (per-vertex RGB) when the
mesh has one, else ``albedo``. Light parameters are exposed to
``mi.traverse`` as ``light_direction`` (unit vector towards the light, in
world space), ``ambient`` and ``diffuse``, all differentiable.

Smooth normals matter: with flat face normals every interior edge is a
discontinuity the sampler ignores, and shading gradients came out 13-26%
off (measured, see the findings note).

.. list-table::
   * - light_direction
     - |vector|
     - Direction towards the light. (Default: (0, 0, 1))
   * - ambient
     - |float|
     - Ambient intensity. (Default: 0.3)
   * - diffuse
     - |float|
     - Directional light intensity. (Default: 0.7)
   * - albedo
     - |rgb|
     - Albedo where the mesh has no ``vertex_albedo``. (Default: 0.5)
   * - silhouette_samples
     - |int|
     - Silhouette samples per frame. (Default: 4096)
   * - sppc
     - |int|
     - Samples per pixel of the interior derivative. (Default: the runtime spp)
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ponymitsuba.integrators.base import SilhouetteAwareIntegrator

ALBEDO_ATTRIBUTE = "vertex_albedo"


def lambertian(albedo, normal, light_direction, ambient, diffuse):
    """albedo * (ambient + diffuse * max(0, l . n)): the shading model of SPEC section 5.

    Shared by this integrator and the batched renderer (`integrators.batched`).
    """
    cosine = dr.maximum(dr.dot(dr.normalize(light_direction), normal), 0.0)
    return albedo * (ambient + diffuse * cosine)


class ShadingIntegrator(SilhouetteAwareIntegrator):
    def __init__(self, props: mi.Properties):
        super().__init__(props)
        direction = props.get("light_direction", mi.ScalarVector3f(0.0, 0.0, 1.0))
        self.light_direction = mi.Vector3f(direction)
        self.ambient = mi.Float(props.get("ambient", 0.3))
        self.diffuse = mi.Float(props.get("diffuse", 0.7))
        albedo = props.get("albedo", 0.5)
        self.albedo = mi.Color3f(albedo)

    def traverse(self, callback):
        flags = mi.ParamFlags.Differentiable
        callback.put("light_direction", self.light_direction, flags)
        callback.put("ambient", self.ambient, flags)
        callback.put("diffuse", self.diffuse, flags)
        callback.put("albedo", self.albedo, flags)

    def parameters_changed(self, keys):
        pass

    def shade(self, scene, si, active):
        # Build every value from the parameters inside the caller's
        # resume_grad scope: a Color3f made outside it is detached.
        albedo = mi.Color3f(self.albedo)
        if si.shape is not None:
            has_attr = si.shape.has_attribute(ALBEDO_ATTRIBUTE, active)
            attr = si.shape.eval_attribute_3(ALBEDO_ATTRIBUTE, si, active & has_attr)
            albedo = dr.select(has_attr, attr, albedo)
        return lambertian(albedo, si.sh_frame.n, self.light_direction, self.ambient, self.diffuse)


mi.register_integrator("ponymitsuba_shading", lambda props: ShadingIntegrator(props))
