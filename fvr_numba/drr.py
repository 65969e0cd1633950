"""Physical digitally reconstructed radiographs (DRRs) from CT volumes in Hounsfield units.

A CT number is HU = 1000 (mu - mu_water) / mu_water, so the linear attenuation coefficient is

    mu(x) = mu_water (1 + HU(x) / 1000)        (air, HU = -1000, has mu = 0),

and a parallel-beam radiograph's transmitted fraction along a ray is Beer-Lambert's

    I / I0 = exp(-int mu dt) = exp(-(mu_water / 1000) int (HU + 1000) dt).

The projection is linear, so ``prepare(volume, units="hu")`` stores the spectrum of
h(x) = max(HU(x) + 1000, 0) once (air and anything below it -> 0: the background is exactly
-1000 HU, and the -1024 / -3000 padding some scanners write outside the field of view counts
as air), optionally with a steeper slope for bone (``bone=(threshold_hu, scale)``: above the
threshold each HU counts ``scale`` times, a pointwise map applied once, before the transform).
``render(spec, view, drr=True, mu_water=mu)`` then renders P = int h dt (HU x length) and
returns exp(-mu P / 1000) as float32 in (0, 1]; mu_water is a free scalar per view (the beam's
effective energy), nothing is prepared again.

Lengths are those of the spectrum's spacing: ``mu_water`` is per mm when the spacing is in mm
(``prepare(spacing=...)``, as ``fvr_numba.io.read_volume`` reports it for medical formats), per
voxel when the spectrum was prepared on the voxel grid.  The band-limited projection rings
slightly below zero in air next to sharp edges; P is clamped at 0 there, so I/I0 <= 1.

mu_water by energy (:data:`MU_WATER_PER_MM`): the NIST mass attenuation coefficients of liquid
water (J. H. Hubbell and S. M. Seltzer, *Tables of X-Ray Mass Attenuation Coefficients and Mass
Energy-Absorption Coefficients*, NISTIR 5632, NIST Standard Reference Database 126, Table 4,
"Water, Liquid"; total attenuation with coherent scattering, as XCOM gives it), mu/rho in
cm^2/g times rho = 1.000 g/cm^3, divided by 10 for per mm.  The default,
:data:`DEFAULT_MU_WATER` = 0.02059 / mm, is water at 60 keV, about the effective energy of a
diagnostic 100-120 kVp beam; :func:`mu_water_at` interpolates the table (log-log) between
30 and 200 keV.  A monoenergetic model: no beam hardening, scatter or detector response.
"""

from __future__ import annotations

import math

import numpy as np

from .validate import check_real

#: Linear attenuation of liquid water per mm by photon energy in keV (NIST, see above).
MU_WATER_PER_MM = {
    30: 0.03756,
    40: 0.02683,
    50: 0.02269,
    60: 0.02059,
    80: 0.01837,
    100: 0.01707,
    150: 0.01505,
    200: 0.01370,
}
DEFAULT_KEV = 60
DEFAULT_MU_WATER = MU_WATER_PER_MM[DEFAULT_KEV]
AIR_HU = -1000.0
UNITS = ("hu",)
#: The bone map's default threshold in HU (cancellous bone starts at about +200 HU).
BONE_THRESHOLD_HU = 200.0


def mu_water_at(kev) -> float:
    """mu of water per mm at ``kev`` (30..200), log-log interpolated in :data:`MU_WATER_PER_MM`."""
    e = check_real("kev", kev, lo=min(MU_WATER_PER_MM), hi=max(MU_WATER_PER_MM))
    if e in MU_WATER_PER_MM:
        return MU_WATER_PER_MM[e]
    ks = sorted(MU_WATER_PER_MM)
    for lo, hi in zip(ks, ks[1:]):
        if lo <= e <= hi:
            t = (math.log(e) - math.log(lo)) / (math.log(hi) - math.log(lo))
            return math.exp((1 - t) * math.log(MU_WATER_PER_MM[lo]) + t * math.log(MU_WATER_PER_MM[hi]))
    return MU_WATER_PER_MM[ks[-1]]  # pragma: no cover - e == the last energy is caught above


def check_units(units):
    if units is None:
        return None
    if not isinstance(units, str) or units.lower() not in UNITS:
        raise ValueError(f"units must be None or 'hu' (CT numbers, for DRRs), got {units!r}")
    return units.lower()


def check_bone(bone):
    """None, a scale (threshold :data:`BONE_THRESHOLD_HU`) or (threshold_hu, scale) -> None or
    a (threshold, scale) pair of floats."""
    if bone is None:
        return None
    if isinstance(bone, (int, float, np.integer, np.floating)) and not isinstance(bone, (bool, np.bool_)):
        thr, scale = BONE_THRESHOLD_HU, bone
    else:
        try:
            thr, scale = bone
        except (TypeError, ValueError):
            raise TypeError(f"bone must be None, a scale or a (threshold_hu, scale) pair, got {bone!r}") from None
    thr = check_real("bone threshold", thr, lo=AIR_HU, lo_open=True)
    scale = check_real("bone scale", scale, lo=0.0)
    return (thr, scale)


def parse_bone(text, names=None):
    """The text form of ``bone``: "threshold_hu,scale" or "scale" (above
    :data:`BONE_THRESHOLD_HU`) -> a checked (threshold, scale) pair, or None for None / blank.

    Parameters
    ----------
    text : str or None
        What the user typed (an HTTP field, a command-line option).
    names : mapping, optional
        How the caller spells ``bone`` in messages (``{"bone": "--bone"}``).

    Returns
    -------
    (float, float) or None

    Raises
    ------
    ValueError
        Malformed text, or a threshold / scale out of range, naming the parameter.
    """
    name = dict(names or {}).get("bone", "bone")
    if text is None or not str(text).strip():
        return None
    try:
        parts = [float(v) for v in str(text).split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise ValueError(f"{name} must be threshold_hu,scale or a scale, got {text!r}")
    try:
        return check_bone(parts[0] if len(parts) == 1 else parts)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: {exc}") from None


def resolve_mu_water(mu_water=None, kev=None, names=None) -> float:
    """A DRR's mu_water per unit length: ``mu_water`` as given, water's at ``kev``
    (:func:`mu_water_at`), or :data:`DEFAULT_MU_WATER`; one of the two at most.

    Parameters
    ----------
    mu_water : float, optional
        Per unit length of the spacing (per mm).
    kev : float, optional
        A photon energy in keV (30 .. 200) instead.
    names : mapping, optional
        How the caller spells the parameters in messages (``{"kev": "--kev", ...}``).

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Both given, or a value out of range.
    """
    nm = {"mu_water": "mu_water", "kev": "kev", **dict(names or {})}
    if mu_water is not None and kev is not None:
        raise ValueError(f"give {nm['mu_water']} or {nm['kev']}, not both")
    if kev is not None:
        return float(mu_water_at(kev))
    if mu_water is None:
        return float(DEFAULT_MU_WATER)
    return check_real(nm["mu_water"], mu_water, lo=0.0, lo_open=True)


#: The Hounsfield values :func:`calibrate_hu` gives the two peaks of an uncalibrated CT: air, and
#: soft tissue (brain, muscle: +20..+50 HU; J. T. Bushberg et al., *The Essential Physics of
#: Medical Imaging*, 3rd ed., table 10-1).
AIR_PEAK_HU = -1000.0
TISSUE_PEAK_HU = 40.0


def calibrate_hu(volume, *, bins: int = 512) -> tuple[np.ndarray, dict]:
    """Hounsfield units for a CT stored in uncalibrated scanner numbers (linear in mu, as every CT
    is), by a two-point calibration on its own histogram: the air peak is -1000 HU and the main
    soft-tissue peak +40 HU (:data:`AIR_PEAK_HU`, :data:`TISSUE_PEAK_HU`), the line through them
    maps every value.  The peaks: Otsu's threshold splits air from the object; air's is the mode
    below it (the volume's minimum, a padding value outside the scanner's field of view, left
    out), soft tissue's the mode above it among values below the object's 90th percentile (bone
    left out).

    Parameters
    ----------
    volume : array (z, y, x)
        Scanner numbers of a CT with air around the object (a head, a body).
    bins : int
        Histogram bins over the value range.

    Returns
    -------
    hu : numpy.ndarray
        float32 HU, the volume's shape.
    info : dict
        ``slope``, ``intercept`` (HU = slope x value + intercept), ``air_peak``, ``tissue_peak``
        (in the volume's values).

    Raises
    ------
    ValueError
        No two separate peaks (a volume that is not a CT with air around it).
    """
    v = np.asarray(volume, dtype=np.float64)
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:
        raise ValueError("calibrate_hu: the volume is constant")
    vals = v[v > lo].ravel()  # the minimum: padding outside the field of view
    hist, edges = np.histogram(vals, bins=bins, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    # Otsu's threshold between air and the object
    w = np.cumsum(hist).astype(np.float64)
    m = np.cumsum(hist * centres)
    wt, mt = w[-1], m[-1]
    between = np.where((w > 0) & (w < wt), (mt * w / wt - m) ** 2 / np.maximum(w * (wt - w), 1e-300), 0.0)
    k = int(np.argmax(between))
    thr = centres[k]
    air = float(centres[: k + 1][np.argmax(hist[: k + 1])])
    obj = vals[vals > thr]
    if obj.size == 0:
        raise ValueError("calibrate_hu: no object above the air (not a CT with air around it)")
    top = np.percentile(obj, 90)
    sel = (centres > thr) & (centres <= top)
    if not sel.any():
        raise ValueError("calibrate_hu: no soft-tissue peak found")
    tissue = float(centres[sel][np.argmax(hist[sel])])
    slope = (TISSUE_PEAK_HU - AIR_PEAK_HU) / (tissue - air)
    intercept = AIR_PEAK_HU - slope * air
    hu = (v * slope + intercept).astype(np.float32)
    return hu, {"slope": slope, "intercept": intercept, "air_peak": air, "tissue_peak": tissue}


def hu_to_h(volume, bone=None) -> np.ndarray:
    """The stored quantity h = max(HU + 1000, 0) (bone-mapped) as a new float32 array, so that
    mu = mu_water h / 1000.  With ``bone=(t, s)``: h = (t + 1000) + s (HU - t) above HU = t."""
    b = check_bone(bone)
    h = np.asarray(volume, dtype=np.float32).copy()
    h += np.float32(-AIR_HU)
    np.maximum(h, np.float32(0.0), out=h)
    if b is not None:
        t = np.float32(b[0] - AIR_HU)
        above = h > t
        h[above] = t + np.float32(b[1]) * (h[above] - t)
    return h


def attenuation(volume, mu_water=DEFAULT_MU_WATER, bone=None) -> np.ndarray:
    """mu(x) per unit length (float64) of a HU volume: mu_water h / 1000 (see :func:`hu_to_h`)."""
    mu = check_real("mu_water", mu_water, lo=0.0, lo_open=True)
    return hu_to_h(volume, bone).astype(np.float64) * (mu / 1000.0)


class CTNumbers:
    """A volume of CT numbers seen as h (:func:`hu_to_h`), converted slab by slab as it is read
    (``shape``, ``dtype`` float32, slicing): the streaming ``prepare`` never holds a float copy of
    the whole volume."""

    def __init__(self, volume, bone=None):
        self._volume = volume
        self._bone = check_bone(bone)
        self.shape = tuple(int(n) for n in np.shape(volume))
        self.dtype = np.dtype(np.float32)
        self.ndim = len(self.shape)

    def __getitem__(self, key):
        return hu_to_h(np.asarray(self._volume[key]), self._bone)

    def __array__(self, dtype=None, copy=None):
        h = hu_to_h(np.asarray(self._volume), self._bone)
        return h if dtype is None else h.astype(dtype)


def prepare_volume(arr, units, bone, background):
    """For ``prepare``: the volume to transform and the background to subtract.  With
    ``units="hu"`` that is h (:func:`hu_to_h`, lazily: :class:`CTNumbers`) and no background
    (h is already 0 in air)."""
    u = check_units(units)
    b = check_bone(bone)
    if u is None:
        raise ValueError("bone= maps CT numbers: it needs units='hu'")
    if background is not None:
        raise ValueError("background is fixed by units='hu' (air, -1000 HU, projects to zero): leave it None")
    if not hasattr(arr, "shape") or not hasattr(arr, "__getitem__"):
        arr = np.asarray(arr)
    return CTNumbers(arr, b), None


def spectrum_info(units, bone) -> dict:
    """What ``Spectrum.info`` records (and the spectrum file keeps) about the stored quantity."""
    b = check_bone(bone)
    return {"units": check_units(units), "hu_offset": -AIR_HU, "bone": None if b is None else list(b)}


def check(spec, drr, mu_water, *, depth_cue=0.0, ambient=None, lights=None):
    """Validate ``render``'s DRR arguments; returns mu_water (float) for a DRR, else None."""
    if drr not in (False, True):
        raise TypeError(f"drr must be True or False, got {drr!r}")
    if not drr:
        if mu_water is not None:
            raise ValueError("mu_water applies to DRRs only: pass drr=True")
        return None
    mu = DEFAULT_MU_WATER if mu_water is None else check_real("mu_water", mu_water, lo=0.0, lo_open=True)
    refused = [
        name
        for name, on in (("lights", bool(lights)), ("ambient", ambient is not None), ("depth_cue", bool(depth_cue)))
        if on
    ]
    if refused:
        raise ValueError(f"a DRR renders physical transmission: {', '.join(refused)} cannot be used with it")
    if spec.info.get("units") != "hu":
        raise ValueError(
            "a DRR needs a volume of CT numbers: this one was prepared without units='hu' (prepare or upload it with units=hu)"
        )
    return mu


def transmission(P: np.ndarray, mu_water: float) -> np.ndarray:
    """I / I0 = exp(-mu_water max(P, 0) / 1000) in place on the float32 line integrals P of h,
    floored at the smallest normal float32 so that it stays in (0, 1]."""
    np.maximum(P, np.float32(0.0), out=P)
    P *= np.float32(-mu_water / 1000.0)
    np.exp(P, out=P)
    np.maximum(P, np.finfo(np.float32).tiny, out=P)
    return P
