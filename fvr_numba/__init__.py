"""fvr-numba: frequency-domain volume rendering (Totsuka & Levoy, SIGGRAPH 1993).

import fvr_numba as fvr
spec = fvr.prepare(volume)                  # once per volume
img = fvr.render(spec, fvr.View(30, 15, 0))  # O(n^2 log n) per view
"""

from . import _jit  # noqa: F401  (configures Numba before any kernel is imported)
from .filters import PRESETS
from .preparation import prepare
from .rendering import default_size, footprint_mask, render, render_many
from .shading import Light
from .spatial import render_spatial
from .spectrum import Spectrum, SpectrumFileError
from .view import View

__all__ = [
    "prepare",
    "render",
    "render_many",
    "View",
    "Light",
    "Spectrum",
    "SpectrumFileError",
    "PRESETS",
    "default_size",
    "footprint_mask",
    "render_spatial",
]
__version__ = "0.2.0"
