"""The shading model both renderers share: lights, the ambient term and the per-channel
coefficients of I_ch = amb_ch P[f] + cgrad_ch P[|grad f|] - 1/2 P[grad f . Lc_ch] (eq. 8), and
the depth cue's R.

:func:`fvr_numba.render` (frequency domain) and :func:`fvr_numba.render_spatial` (its
ray-marching twin) take the same ``lights``/``ambient`` arguments, checked here, and weigh
their channels with the same :func:`channel_coefficients`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .validate import check_real, check_vector3

#: The most lights a view may have (both renderers, the HTTP query and the command line).
MAX_LIGHTS = 8


@dataclass(frozen=True)
class Light:
    """A hemispherical light (eq. 8).

    ``direction`` is in view coordinates (right, up, toward the viewer) and points toward the
    light; ``color`` is linear RGB and carries the light's strength.
    """

    direction: tuple = (1.0, 0.0, 0.0)
    color: tuple = (1.0, 1.0, 1.0)

    def __post_init__(self):
        d = check_vector3("Light.direction", self.direction, nonzero=True)
        c = check_vector3("Light.color", self.color, nonneg=True)
        object.__setattr__(self, "direction", tuple(d / np.linalg.norm(d)))
        object.__setattr__(self, "color", tuple(c))

    def world(self, R: np.ndarray) -> np.ndarray:
        """L = r U - u W - t V (unit, world x, y, z): image rows run down, V away from the eye."""
        r, u, t = self.direction
        L = r * R[:, 0] - u * R[:, 1] - t * R[:, 2]
        return L / np.linalg.norm(L)


def check_lights(lights) -> list:
    """None, one Light or a list of at most MAX_LIGHTS Lights -> list."""
    if lights is None:
        return []
    if isinstance(lights, Light):
        lights = [lights]
    try:
        lights = list(lights)
    except TypeError:
        raise TypeError(f"lights must be a list of fvr_numba.Light objects, got {lights!r}") from None
    if len(lights) > MAX_LIGHTS:
        raise ValueError(f"at most {MAX_LIGHTS} lights are supported, got {len(lights)}")
    for light in lights:
        if not isinstance(light, Light):
            raise TypeError(f"lights must be fvr_numba.Light objects, got {light!r}")
    return lights


def check_ambient(ambient) -> np.ndarray | None:
    """None, a non-negative number or an RGB triple -> None or a (3,) array."""
    if ambient is None:
        return None
    if isinstance(ambient, (int, float, np.integer, np.floating)) and not isinstance(ambient, (bool, np.bool_)):
        a = check_real("ambient", ambient, lo=0.0)
        return np.array([a, a, a])
    if isinstance(ambient, (bool, np.bool_, str, bytes)):
        raise TypeError(f"ambient must be a number or an RGB triple, got {ambient!r}")
    return check_vector3("ambient", ambient, nonneg=True)


def channel_coefficients(R: np.ndarray, ambient, lights):
    """(amb, cgrad, Lc): per output channel the ambient weight of P[f], the weight of P[|grad f|]
    and the light vector whose moment is subtracted (sum_i color_i,ch L_i, world x, y, z):
    I_ch = amb_ch P[f] + cgrad_ch P[|grad f|] - 1/2 P[grad f . Lc_ch].  One grey channel with
    amb = 1 when neither is given."""
    amb = check_ambient(ambient)
    if lights:
        amb = np.zeros(3) if amb is None else amb
        Lc = np.zeros((3, 3))
        cg = np.zeros(3)
        for light in lights:
            col = np.asarray(light.color)
            Lc += col[:, None] * light.world(R)[None, :]
            cg += 0.5 * col
        return amb, cg, Lc
    if amb is not None:
        return amb, np.zeros(3), np.zeros((3, 3))
    return np.ones(1), np.zeros(1), np.zeros((1, 3))


def half_diagonal(shape, spacing=(1.0, 1.0, 1.0)) -> float:
    """R of the depth cue: half the (physical) distance between opposite corner voxel centres."""
    n = np.asarray(shape, dtype=np.float64)
    sp = np.asarray(spacing, dtype=np.float64)
    return max(0.5 * float(np.linalg.norm((n - 1.0) * sp)), 0.5 * float(sp.min()))
