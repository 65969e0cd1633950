"""Polyenergetic DRRs of a materials spectrum: tube spectra and mass attenuation (issue 22).

With the projections R_m of the partial densities rho_m (``prepare(units="hu",
materials="auto")``, :mod:`fvr_numba.channels`) a parallel-beam radiograph through a
polyenergetic beam is

    I / I0 = sum_E w(E) exp(-sum_m (mu/rho)_m(E) R_m) / sum_E w(E),

w(E) = S(E) for a photon-counting detector, E S(E) for an energy-integrating one (the default).
The exponent's materials differ in how fast their attenuation falls with energy (bone's
calcium and phosphorus far more than soft tissue), so the low-energy photons are absorbed
first along thick or bony paths: the beam hardens and the bone / soft-tissue contrast falls
with the tube voltage -- what a monoenergetic DRR (``kev=``) cannot show.

Sources (the optional extra ``drr``: ``pip install -e '.[drr]'``; they are used rather than
hand-copied tables so that every kVp, filtration and energy grid comes from maintained,
validated physics):

* S(E): **spekpy** (G. Poludniowski et al., *Med. Phys.* 48 (2021) 3630; tungsten anode,
  ``Spek(kvp, th=12 degrees, dk=1 keV)`` filtered by ``filtration`` in mm), or a user array
  of (keV, fluence);
* (mu/rho)(E): **xraydb** (the Elam et al. 2002 tables, ``xraydb.mu_elam``, total attenuation
  with coherent scattering), composed by the mixture rule from the elemental mass fractions of
  ICRU Report 44 (1989) soft tissue and cortical bone and of dry air, as the NIST table of
  Hubbell and Seltzer (NISTIR 5632, Table 2) lists them.  xraydb's own material database has
  neither tissue, so the fractions are the ones below.

Lengths: R_m is in g/cm^3 times the spacing's unit, taken as mm (``fvr_numba.io.read_volume``
reports medical spacings in mm): the exponent uses R_m / 10 in g/cm^2.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ._jit import parallel_for
from .validate import check_real

#: Elemental mass fractions (ICRU Report 44; dry air near sea level), via NISTIR 5632 Table 2.
COMPOSITION = {
    "air": {"C": 0.000124, "N": 0.755268, "O": 0.231781, "Ar": 0.012827},
    "soft": {
        "H": 0.102,
        "C": 0.143,
        "N": 0.034,
        "O": 0.708,
        "Na": 0.002,
        "P": 0.003,
        "S": 0.003,
        "Cl": 0.002,
        "K": 0.003,
    },
    "bone": {
        "H": 0.034,
        "C": 0.155,
        "N": 0.042,
        "O": 0.435,
        "Na": 0.001,
        "Mg": 0.002,
        "P": 0.103,
        "S": 0.003,
        "Ca": 0.225,
    },
    "water": {"H": 0.111894, "O": 0.888106},
}
#: spekpy's tungsten-anode range (kV).
KVP_RANGE = (10.0, 500.0)
DETECTORS = ("energy", "counting")
DEFAULT_FILTRATION = (("Al", 2.5),)
ANODE_ANGLE = 12.0
#: Energy bins weighing less than this fraction of the beam are left out (each changes I/I0 by less).
_NEGLIGIBLE = 1e-7
_MISSING = (
    "polyenergetic DRRs need the spekpy and xraydb packages: pip install spekpy xraydb "
    "(or, in the project's folder, .venv/bin/pip install -e '.[drr]')"
)


class MissingExtraError(ImportError):
    """An optional dependency (the ``drr`` extra) is not installed."""


def _import(name):
    try:
        return __import__(name)
    except ImportError:
        raise MissingExtraError(_MISSING) from None


def check_filtration(filtration, name="filtration") -> tuple:
    """((element, mm), ...) sorted, from a mapping or pairs; None -> :data:`DEFAULT_FILTRATION`."""
    if filtration is None:
        return DEFAULT_FILTRATION
    items = filtration.items() if isinstance(filtration, dict) else filtration
    out = []
    try:
        for el, mm in items:
            if not isinstance(el, str) or not el.isalpha() or len(el) > 2:
                raise ValueError(f"{name}: {el!r} is not an element symbol (Al, Cu, Be, ...)")
            out.append((el[0].upper() + el[1:].lower(), check_real(f"{name}[{el}]", mm, lo=0.0)))
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ValueError) and str(exc).startswith(name):
            raise
        raise ValueError(f"{name} must map element symbols to millimetres, got {filtration!r}") from None
    return tuple(sorted(out))


def check_kvp(kvp, name="kvp") -> float:
    """kVp within spekpy's range (ValueError naming ``name`` otherwise)."""
    v = check_real(name, kvp)
    if not KVP_RANGE[0] <= v <= KVP_RANGE[1]:
        raise ValueError(f"{name} must be within spekpy's range {KVP_RANGE[0]:g} to {KVP_RANGE[1]:g} kV, got {kvp!r}")
    return v


def check_beam(beam, name="beam") -> tuple:
    """A user spectrum: (n, 2) of (keV > 0, fluence >= 0, not all 0) -> ((keV, fluence), ...)."""
    a = np.asarray(beam, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < 1:
        raise ValueError(f"{name} must be an (n, 2) array of (keV, fluence), got shape {a.shape}")
    if not np.isfinite(a).all() or (a[:, 0] <= 0).any() or (a[:, 1] < 0).any() or not a[:, 1].sum() > 0:
        raise ValueError(f"{name}: energies must be > 0 keV, fluences >= 0 and finite, not all zero")
    return tuple(map(tuple, a.tolist()))


@lru_cache(maxsize=64)
def tube_spectrum(kvp: float, filtration: tuple = DEFAULT_FILTRATION) -> tuple[np.ndarray, np.ndarray]:
    """(keV, fluence) of a tungsten tube at ``kvp`` through ``filtration`` (spekpy, 1 keV bins).

    Parameters
    ----------
    kvp : float
    filtration : tuple of (element, mm)

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)

    Raises
    ------
    MissingExtraError
        spekpy is not installed.
    ValueError
        kVp out of range or a filter spekpy does not know.
    """
    spekpy = _import("spekpy")
    kvp = check_kvp(kvp)
    s = spekpy.Spek(kvp=kvp, th=ANODE_ANGLE, dk=1.0)
    for el, mm in filtration:
        if mm > 0:
            try:
                s.filter(el, mm)
            except Exception as exc:  # spekpy raises bare Exceptions
                raise ValueError(f"filtration: spekpy does not know {el!r} ({exc})") from None
    k, f = s.get_spectrum()
    k, f = np.asarray(k, np.float64), np.asarray(f, np.float64)
    keep = f > 0
    return k[keep], f[keep]


@lru_cache(maxsize=256)
def mass_attenuation(material: str, energies: tuple) -> np.ndarray:
    """(mu/rho)(E) in cm^2/g of ``material`` (a key of :data:`COMPOSITION`) at ``energies`` keV.

    Raises
    ------
    MissingExtraError
        xraydb is not installed.
    """
    xraydb = _import("xraydb")
    ev = np.asarray(energies, np.float64) * 1000.0
    mu = np.zeros(len(ev))
    for el, w in COMPOSITION[material].items():
        mu += w * np.asarray(xraydb.mu_elam(el, ev, kind="total"), np.float64)
    return mu


@lru_cache(maxsize=64)
def table(materials: tuple, kvp=None, filtration=DEFAULT_FILTRATION, detector="energy", beam=None, kev=None):
    """(w (E,), mu (C, E)) of a beam: normalised detector weights and the materials' mass
    attenuation (cm^2/g); one of ``kvp`` (spekpy), ``beam`` ((keV, fluence) pairs) or ``kev``
    (one energy).  Cached per (materials, kvp, filtration, detector, beam, kev)."""
    if kev is not None:
        k, f = np.array([float(kev)]), np.array([1.0])
    elif beam is not None:
        a = np.asarray(beam, np.float64)
        k, f = a[:, 0], a[:, 1]
    else:
        k, f = tube_spectrum(float(kvp), filtration)
    w = f * (k if detector == "energy" else 1.0)
    keep = w >= _NEGLIGIBLE * w.sum()  # bins that cannot move I/I0 (the filtered low energies)
    k, w = k[keep], w[keep]
    w = w / w.sum()
    mu = np.stack([mass_attenuation(m, tuple(k.tolist())) for m in materials])
    return w, mu


def transmission(R: np.ndarray, w: np.ndarray, mu: np.ndarray, length_to_cm: float = 0.1) -> np.ndarray:
    """I / I0 (float32 (H, W), in (0, 1]) from the material projections R (C, H, W) in
    g/cm^3 x length (clamped at 0), weights w (E,) and mu (C, E) in cm^2/g.

    The exact sum over every energy bin, fused per pixel in float64 (the Numba kernel
    :func:`fvr_numba.kernels.poly._transmit`, pixel blocks on the kernel threads; each block is
    computed alone, so the result does not depend on the number of threads).  Its error against
    the float64 sum with libm's exp: a relative 9.8e-10 (:func:`fvr_numba.kernels.poly.exp_error_bound`)
    plus float32's rounding of the result, and an absolute 4.2e-18 where an exponent is below -40.

    Parameters
    ----------
    R : numpy.ndarray
        (C, H, W) projections of the partial densities.
    w, mu : numpy.ndarray
        From :func:`table`.
    length_to_cm : float
        The spacing's unit in cm (0.1: mm).

    Returns
    -------
    numpy.ndarray
        float32 (H, W).

    Raises
    ------
    ValueError
        ``R``'s channels are not ``mu``'s materials, or ``w`` and ``mu`` do not have the same energies.
    """
    from .kernels import poly as KP

    R = np.asarray(R)
    C = R.shape[0]
    w = np.ascontiguousarray(w, np.float64)
    mu = np.asarray(mu, np.float64)
    if mu.ndim != 2 or mu.shape != (C, len(w)):
        raise ValueError(
            f"mu must be (C, E) = ({C}, {len(w)}) for R's {C} channels and w's {len(w)} energies, got {mu.shape}"
        )
    flat = np.ascontiguousarray(R.reshape(C, -1), np.float32)
    A = np.ascontiguousarray(-float(length_to_cm) * mu.T)  # (E, C), float64
    out = np.empty(flat.shape[1], np.float32)
    parallel_for(KP._transmit, -(-flat.shape[1] // KP.BLOCK), flat, A, w, out)
    np.clip(out, np.finfo(np.float32).tiny, 1.0, out=out)
    return out.reshape(R.shape[1:])


def effective_mu(t_cm, material="water", **beam) -> float:
    """-ln(I/I0) / t (1/cm) of a slab of ``material`` at its ICRU / NIST density (water 1.0)
    ``t_cm`` thick, computed directly from the beam's table (a reference for tests)."""
    rho = {"water": 1.0, "soft": 1.06, "bone": 1.92, "air": 0.001205}[material]
    w, mu = table((material,), **beam)
    return -math.log(float(w @ np.exp(-mu[0] * rho * t_cm))) / t_cm
