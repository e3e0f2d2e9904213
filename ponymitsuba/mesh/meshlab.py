"""pymeshlab filter calls with every parameter spelled out.

pymeshlab keeps state between filter calls in one process: a parameter left
out of a call can take the value another call set, so the same input gave a
different built-in animal after an unrelated decimation elsewhere in the
process (measured: vertices 1.9 units apart). Every call here passes the
full parameter list, defaults included.
"""

from __future__ import annotations

import pymeshlab

_DECIMATION_DEFAULTS = dict(
    targetfacenum=6, targetperc=0.0, qualitythr=0.3, preserveboundary=False, boundaryweight=1.0,
    preservenormal=False, preservetopology=False, optimalplacement=True, planarquadric=False,
    planarweight=0.001, qualityweight=False, autoclean=True, selected=False,
)
_TAUBIN_DEFAULTS = dict(lambda_=0.5, mu=-0.53, stepsmoothnum=10, selected=False)


def decimate(ms: pymeshlab.MeshSet, **params) -> None:
    """Quadric edge-collapse decimation with every parameter explicit."""
    unknown = set(params) - set(_DECIMATION_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown decimation parameters {sorted(unknown)}")
    ms.meshing_decimation_quadric_edge_collapse(**{**_DECIMATION_DEFAULTS, **params})


def taubin_smooth(ms: pymeshlab.MeshSet, **params) -> None:
    """Taubin smoothing with every parameter explicit."""
    ms.apply_coord_taubin_smoothing(**{**_TAUBIN_DEFAULTS, **params})


def isotropic_remesh(ms: pymeshlab.MeshSet, target_length: float, iterations: int = 10) -> None:
    """Isotropic explicit remeshing with every parameter explicit."""
    ms.meshing_isotropic_explicit_remeshing(
        iterations=iterations, adaptive=False, selectedonly=False, targetlen=pymeshlab.PureValue(target_length),
        featuredeg=30.0, checksurfdist=True, maxsurfdist=pymeshlab.PercentageValue(1.0), splitflag=True,
        collapseflag=True, swapflag=True, smoothflag=True, reprojectflag=True,
    )
