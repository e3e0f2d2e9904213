"""The differentiable renderer: the one place where torch tensors cross into drjit and back."""

from ponymitsuba.render.bridge import Lights, RenderSettings, release_scenes, render
from ponymitsuba.render.pbr import PbrLight, PbrMaterial

__all__ = ["Lights", "PbrLight", "PbrMaterial", "RenderSettings", "release_scenes", "render"]
