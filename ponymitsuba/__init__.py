"""ponymitsuba: Ponymation (articulated 3D animal motion from video) on Mitsuba 3.

The core library. Importing it does not import Mitsuba: the rendering parts
(`ponymitsuba.backend`, `ponymitsuba.scenes`, `ponymitsuba.integrators`) load
it on first use, after libLLVM discovery.
"""

__version__ = "0.1.0"
