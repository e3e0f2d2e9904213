"""The plumbing shared by ponymitsuba's projective-sampling integrators.

`SilhouetteAwareIntegrator` is a small `PSIntegrator` (Mitsuba's projective
sampling base, the only one that differentiates visibility since 3.5) for
one-bounce integrators whose radiance at a surface point is a closed-form
function (`shade`). It adds two things the stock base lacks:

* the primarily-visible silhouette pass splats the *alpha* difference as
  well as the colour one, so a mask read from alpha gets a silhouette
  derivative (the stock pass splats colour only);
* a fixed silhouette sample budget per frame (``silhouette_samples``)
  instead of ``pixels x spp``: the measured main cost lever on a CPU.

Subclasses implement `shade(scene, si, active) -> Color3f` (evaluated inside
``dr.resume_grad`` during differentiation, so parameters it reads get
gradients) and may override `background(...)`.

Parameters shared by all subclasses:

.. list-table::
   * - silhouette_samples
     - |int|
     - Silhouette samples per frame for the visibility derivative; 0 uses
       ``pixels x spp`` like Mitsuba's own integrators. (Default: 4096)
   * - sppc
     - |int|
     - Samples per pixel of the continuous (interior) derivative; 0 disables it.
       (Default: the runtime spp)
   * - sppp
     - |int|
     - Set to 0 to disable the silhouette derivative. (Default: enabled)
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

PSIntegrator = mi.ad.integrators.common.PSIntegrator


def silhouette_foreground(ss: mi.SilhouetteSample3f, active: mi.Bool) -> mi.SurfaceInteraction3f:
    """The surface interaction at a silhouette sample's point, as the camera ray that hits it sees it."""
    pi_fg = dr.zeros(mi.PreliminaryIntersection3f)
    pi_fg.valid = active
    pi_fg.t = 1
    pi_fg.prim_index = ss.prim_index
    pi_fg.prim_uv = ss.uv
    pi_fg.shape = ss.shape
    return pi_fg.compute_surface_interaction(mi.Ray3f(ss.p - ss.d, ss.d), mi.RayFlags.All, active)


class SilhouetteAwareIntegrator(PSIntegrator):
    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.silhouette_samples = int(props.get("silhouette_samples", 4096))
        if self.silhouette_samples < 0:
            raise ValueError(f"silhouette_samples must be >= 0, got {self.silhouette_samples}")
        # One bounce only: no indirect silhouettes (their octree guiding pass
        # alone costs 0.4-0.6 s per step), and no radiative backpropagation.
        self.sppi = 0
        self.max_depth = 1
        self.radiative_backprop = False
        self.sample_border_warning = False

    # ---------------------------------------------------------------- subclass API
    def shade(self, scene: mi.Scene, si: mi.SurfaceInteraction3f, active: mi.Bool) -> mi.Color3f:
        raise NotImplementedError

    def background(self, scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool) -> mi.Color3f:
        return mi.Color3f(0.0)

    # ------------------------------------------------------------ PSIntegrator API
    def sample(self, mode, scene, sampler, ray, depth=None, δL=None, state_in=None, active=True,
               project=False, si_shade=None, **kwargs):
        primal = mode == dr.ADMode.Primal
        active = mi.Bool(active)
        with dr.resume_grad(when=not primal):
            if si_shade is not None:
                si = si_shade
            else:
                si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
            hit = active & si.is_valid()
            L = dr.select(hit, self.shade(scene, si, hit), self.background(scene, ray, active & ~hit))
        return L, hit, [], None

    def sample_radiance_difference(self, scene, ss, curr_depth, sampler, wavelengths, active):
        colour, _, valid = self.silhouette_difference(scene, ss, sampler, wavelengths, active)
        return colour, valid

    def silhouette_difference(self, scene, ss, sampler, wavelengths, active):
        """(colour difference, alpha difference, valid) of the rays that hit / miss the silhouette at ss."""
        # Background: the ray continued past the silhouette point.
        ray_bg = ss.spawn_ray(wavelengths)
        si_bg = scene.ray_intersect(ray_bg, ray_flags=mi.RayFlags.All, coherent=False, active=active)
        hit_bg = active & si_bg.is_valid()
        colour_bg = dr.select(hit_bg, self.shade(scene, si_bg, hit_bg), self.background(scene, ray_bg, active & ~hit_bg))

        # Foreground: the silhouette point itself, shaded from the camera side.
        si_fg = silhouette_foreground(ss, active)
        # No shading-normal surgery here (Mitsuba's direct_projective turns
        # normals that face away back towards the camera): `shade` is a
        # closed form of the interpolated normal that the primal render uses
        # unchanged right up to the silhouette, so the foreground value must
        # use it unchanged too, or the two disagree (a 5-9% gradient bias).
        colour_fg = self.shade(scene, si_fg, active)

        colour = colour_fg - colour_bg
        alpha = dr.select(hit_bg, 0.0, 1.0)
        valid = active & ((dr.max(dr.abs(colour)) > 0) | (alpha > 0))
        return colour, mi.Float(alpha), valid

    def render_primarily_visible_silhouette(self, scene, sensor, sampler, spp):
        film = sensor.film()
        width, height = film.crop_size()
        budget = self.silhouette_samples
        if budget > 0:
            # A fixed budget per frame: the estimator's cost stops scaling with image area.
            sampler = sensor.sampler().fork()
            sampler.set_sample_count(1)
            sampler.seed(self._silhouette_seed, budget)
            scale = float(width * height) / budget
        else:
            scale = 1.0 / spp

        with dr.suspend_grad():
            sensor_center = sensor.world_transform() @ mi.Point3f(0)
            ss = self.proj_detail.sample_primarily_visible_silhouette(scene, sensor_center, sampler.next_2d(), True)
            active = ss.is_valid() & (ss.pdf > 0)
            jacobian = self.proj_detail.sensor_jacobian(sensor, ss)

            # Is the silhouette point visible from the sensor and inside the frustum?
            ss_invert = mi.SilhouetteSample3f(ss)
            ss_invert.d = -ss_invert.d
            ray_test = ss_invert.spawn_ray()
            ray_test.maxt = dr.norm(sensor_center - ray_test.o) * (1 - mi.math.ShadowEpsilon)
            active &= ~scene.ray_test(ray_test, active)
            it = dr.zeros(mi.Interaction3f)
            it.p = ss.p
            sensor_ds, _ = sensor.sample_direction(it, mi.Point2f(0), active)
            active &= sensor_ds.pdf != 0
            wavelengths, _ = sensor.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f), 0, active)

            colour, alpha, valid = self.silhouette_difference(scene, ss, sampler, wavelengths, active)
            active &= valid

        si = dr.zeros(mi.SurfaceInteraction3f)
        si.p = ss.p
        si.prim_index = ss.prim_index
        si.uv = ss.uv
        motion = dr.dot(ss.shape.differential_motion(dr.detach(si), active), ss.n)
        weight = motion * dr.rcp(ss.pdf) * jacobian * scale

        film.prepare(self.aov_names())
        block = film.create_block(normalize=True)
        block.set_coalesce(False)
        values = [colour.x * weight, colour.y * weight, colour.z * weight]
        if block.channel_count() >= 5:  # RGBA film: carry the mask's difference too
            values.append(alpha * weight)
        values += [mi.Float(0.0)] * (block.channel_count() - len(values))
        block.put(pos=sensor_ds.uv, values=values, active=active)
        film.put_block(block)
        return film.develop()

    _silhouette_seed = 0x5117

    def render_ad(self, scene, sensor, seed, spp, mode):
        # Decorrelate the fixed-budget silhouette samples across calls. Pass
        # `seed` as an opaque mi.UInt32: a Python int is baked into the
        # kernels as a literal, and every new seed then recompiles them.
        self._silhouette_seed = mi.UInt32(seed) * 7919 + 0x5117
        return super().render_ad(scene, sensor, seed, spp, mode)

    def to_string(self):
        return f"{type(self).__name__}[silhouette_samples={self.silhouette_samples}]"
