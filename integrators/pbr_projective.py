"""Mitsuba's projective integrators with the sun's direction differentiated.

``direct_projective`` and ``prb_projective`` (Mitsuba 3.9.1) detach the
direction of every emitter sample drawn from an *infinite* emitter: right for
an environment map (its texels get their gradient through the emitter's
value), but a directional light's sample direction is then a constant, and
the gradient of its ``to_world`` (the sun's direction) comes out exactly 0.

The integrators registered here are Mitsuba's own, with one line of their
``sample()`` changed: for an emitter flagged ``DeltaDirection`` the sample
direction is recomputed, attached, from the emitter itself. The primal image
is the same; nothing else changes. The change is applied to Mitsuba's source
text at import, and the import fails loudly if that line is not found (a
Mitsuba other than the pinned version): then port the line by hand.

========================================  =====================
name                                      patched from
========================================  =====================
ponymitsuba_direct_projective             ``direct_projective``
ponymitsuba_prb_projective                ``prb_projective``
========================================  =====================
"""

from __future__ import annotations
import __future__

import inspect
import linecache
import textwrap

import drjit as dr

from ponymitsuba.backend import mitsuba
from ponymitsuba.errors import BackendError

mi = mitsuba()

from mitsuba.python.ad.integrators import direct_projective as _direct  # noqa: E402
from mitsuba.python.ad.integrators import prb_projective as _prb  # noqa: E402


def attached_delta_direction(ds, si, active):
    """`ds.d`, re-attached to the emitter's parameters where the emitter is a delta direction (the sun).

    A directional emitter's sample does not depend on the random sample, so
    drawing it again with gradients enabled gives the same direction, now a
    function of its ``to_world``.
    """
    delta = mi.has_flag(ds.emitter.flags(), mi.EmitterFlags.DeltaDirection)
    attached, _ = ds.emitter.sample_direction(si, mi.Point2f(0.5, 0.5), active & delta)
    return dr.select(delta, attached.d, ds.d)


def _patched_sample(cls, module, old: str, new: str):
    source = textwrap.dedent(inspect.getsource(cls.sample))
    if source.count(old) != 1:
        raise BackendError(
            f"cannot patch {cls.__name__}.sample of Mitsuba {getattr(mi, 'MI_VERSION', '?')}: the line {old.strip()!r} "
            "is not there once; see ponymitsuba/integrators/pbr_projective.py"
        )
    source = source.replace(old, new)
    # `dr.syntax` (prb_projective) reads the function's source again: give it a file name linecache knows.
    filename = f"<ponymitsuba patched {cls.__name__}.sample>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    namespace = dict(vars(module))
    namespace["attached_delta_direction"] = attached_delta_direction
    exec(compile(source, filename, "exec", flags=__future__.annotations.compiler_flag, dont_inherit=True), namespace)
    return namespace["sample"]


class DirectProjectiveSun(_direct.DirectProjectiveIntegrator):
    """``direct_projective`` with a differentiable directional light."""


class PathProjectiveSun(_prb.PathProjectiveIntegrator):
    """``prb_projective`` with a differentiable directional light."""


DirectProjectiveSun.sample = _patched_sample(
    _direct.DirectProjectiveIntegrator,
    _direct,
    "ds_em_diff.d = dr.select(~is_infinite, ds_em_diff.d, ds_em.d)",
    "ds_em_diff.d = dr.select(~is_infinite, ds_em_diff.d, attached_delta_direction(ds_em, si, active_em))",
)
PathProjectiveSun.sample = _patched_sample(
    _prb.PathProjectiveIntegrator,
    _prb,
    "ds_diff.d = dr.select(~is_infinite, ds_diff.d, ds.d)",
    "ds_diff.d = dr.select(~is_infinite, ds_diff.d, attached_delta_direction(ds, si, active_em))",
)

mi.register_integrator("ponymitsuba_direct_projective", lambda props: DirectProjectiveSun(props))
mi.register_integrator("ponymitsuba_prb_projective", lambda props: PathProjectiveSun(props))

INTEGRATOR_NAMES = {"direct_projective": "ponymitsuba_direct_projective", "prb_projective": "ponymitsuba_prb_projective"}
