"""The differentiable renderer: the one place where torch tensors cross into drjit and back."""

from ponymitsuba.render.bridge import Lights, RenderSettings, release_scenes, render

__all__ = ["Lights", "RenderSettings", "release_scenes", "render"]
