"""fvr-numba: frequency-domain volume rendering (Totsuka & Levoy, SIGGRAPH 1993).

import fvr_numba as fvr
spec = fvr.prepare(volume)                  # once per volume
img = fvr.render(spec, fvr.View(30, 15, 0))  # O(n^2 log n) per view
renderer = fvr.Renderer(spec, 256)           # options checked once, many views
imgs = renderer.many([fvr.View(a, 20, 0) for a in range(0, 360, 30)])

The submodules (``fvr.io``, ``fvr.batch``, ``fvr.poses``, ``fvr.drr``, ``fvr.imaging``, ...) are
reachable as attributes, imported when first used.
"""

import importlib as _importlib

from . import _jit  # noqa: F401  (configures Numba before any kernel is imported)
from .filters import PRESETS, AccuracyWarning
from .rendering import Renderer, default_size, footprint_mask, render, render_many
from .shading import Light
from .spectrum import Spectrum, SpectrumFileError
from .view import View

#: Names of the package imported when first used (PEP 562): ``prepare`` brings the preparation's
#: passes and kernels, which rendering a kept spectrum (``fvr render demo``'s second run,
#: :mod:`fvr_numba.demo_cache`) does not need.
_LAZY = {"prepare": "preparation", "render_spatial": "spatial"}

__all__ = [
    "prepare",
    "render",
    "render_many",
    "Renderer",
    "View",
    "Light",
    "Spectrum",
    "SpectrumFileError",
    "PRESETS",
    "AccuracyWarning",
    "default_size",
    "footprint_mask",
    "render_spatial",
]
__version__ = "0.2.0"

#: The submodules importable as attributes of the package (PEP 562).
SUBMODULES = (
    "aliasing",
    "batch",
    "channel_render",
    "channels",
    "chirpz",
    "cli",
    "demo_cache",
    "drr",
    "errors",
    "extraction",
    "filters",
    "geometry",
    "imaging",
    "io",
    "kernels",
    "layout",
    "orientation",
    "parsing",
    "planning",
    "polychromatic",
    "poses",
    "preparation",
    "rendering",
    "shading",
    "spatial",
    "spectrum",
    "streaming",
    "testing",
    "turntable",
    "validate",
    "view",
)


def __getattr__(name):
    if name in _LAZY:
        value = getattr(_importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in SUBMODULES:
        return _importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(SUBMODULES) | set(_LAZY))
