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

Cost: the sum is one exponential per energy and pixel.  A view renders it on fewer energies
(:func:`nodes_table`, :func:`reduce_nodes`): groups of adjacent 1 keV bins are replaced by two
nodes each (a two-point Gauss rule along the group's principal direction in (mu_air, mu_soft,
mu_bone)), as long as a bound proven for every projection R >= 0 (Taylor's remainder, each
monomial's supremum) keeps the whole within :data:`NODE_TOL` = 1e-5 of the exact I/I0 (at
120 kVp: 108 bins -> 43 nodes, bound 6.8e-6; the error sampled on 300 000 projections up to
80 g/cm^2 of soft tissue and 40 of bone: 4.6e-7).  The kernel (:func:`transmission`) sums in
float64.  The exact sum of every bin: ``transmission(render(spec, view, channels=True),
*table(spec.channels, kvp=...))``.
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
#: The bound on |I/I0 - exact| of the fewer energy nodes a view uses (:func:`reduce_nodes`), by
#: default and for ``high``'s spectra; a preset's is :func:`node_tolerance`.
NODE_TOL = 1e-5
#: A view's node bound lies this far below its spectrum's accuracy bound (filters.BOUND_DB): an
#: absolute error of I/I0 (<= 1) that far below a relative bound on the image cannot move it.
NODE_MARGIN_DB = 40.0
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


# ----------------------------------------------------------------------------- fewer energy nodes
def _outer_sum(w: np.ndarray, D: np.ndarray, k: int) -> np.ndarray:
    """sum_e w[e] D[:, e] (x) ... (x) D[:, e] (k factors): a (C,) * k tensor."""
    C = D.shape[0]
    t = w[None, :] * D  # (C, n)
    for _ in range(k - 1):
        t = (t[..., None, :] * D.reshape((1,) * (t.ndim - 1) + (C, D.shape[1]))).reshape(t.shape[:-1] + (C, -1))
    return t.sum(axis=-1)


@lru_cache(maxsize=8)
def _counts(C: int, k: int) -> np.ndarray:
    """(C,) * k + (C,): how many times each axis occurs in each index tuple of a k-tensor."""
    idx = np.indices((C,) * k).reshape(k, -1).T
    return np.stack([(idx == i).sum(axis=1) for i in range(C)], axis=1).reshape((C,) * k + (C,))


def _monomial_sups(m: np.ndarray, k: int) -> np.ndarray:
    """S[i1..ik] = sup_{R >= 0} e^(-m . R) R_i1 ... R_ik = prod_i (a_i / (e m_i))^(a_i), a_i the
    times axis i occurs (each factor's own supremum: a bound of the product's)."""
    cnt = _counts(len(m), k)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(cnt > 0, (cnt / (math.e * m)) ** cnt, 1.0)
    return f.prod(axis=-1)


def _group_rule(w: np.ndarray, mu: np.ndarray):
    """Two nodes for the bins (w (n,), mu (C, n)) of one group and the bound of their error.

    The nodes lie on the group's principal axis u through its mean mu_bar, placed and weighed
    by the two-point Gauss rule of the bins' coordinates t along u (the weights and the moments
    of t up to the third matched).  With delta = mu - mu_bar and the Taylor expansion of
    exp(-delta . R) to the third order (Lagrange's remainder), for every R >= 0

        |sum_e w_e e^(-mu_e . R) - sum_j W_j e^(-nu_j . R)|
            <= e^(-m . R) [ |D2|[R, R] / 2 + |D3|[R, R, R] / 6 + T4[R, R, R, R] / 24 ],

    D2, D3 the differences of the second and third moment tensors of delta (bins minus nodes;
    the zeroth and first agree), T4 = sum_e w_e |delta_e|^4 + sum_j W_j |delta_j|^4 (the
    remainders, bounded one by one), m the componentwise minimum of every mu_e and nu_j (so
    e^(-m . R) bounds every exponential weighing a remainder).  Each monomial's supremum over
    R >= 0 (:func:`_monomial_sups`) bounds the whole: the returned bound holds for every
    projection, however thick.  Returns (nodes (C, J), weights (J,), bound).
    """
    W = float(w.sum())
    mb = mu @ w / W
    D = mu - mb[:, None]
    M2 = (w * D) @ D.T
    lam, vec = np.linalg.eigh(M2)
    u = vec[:, -1]
    t = u @ D
    m2 = float(w @ t**2) / W
    if not m2 > 0.0:
        return mb[:, None], np.array([W]), 0.0
    c1 = -(float(w @ t**3) / W) / m2  # the orthogonal polynomial x^2 + c1 x - m2 (two-point Gauss)
    disc = math.sqrt(c1 * c1 + 4.0 * m2)
    t1, t2 = 0.5 * (-c1 - disc), 0.5 * (-c1 + disc)
    Wj = np.array([t2 / (t2 - t1), -t1 / (t2 - t1)]) * W
    Dj = np.outer(u, [t1, t2])
    nodes = mb[:, None] + Dj
    m = np.minimum(mu.min(axis=1), nodes.min(axis=1))
    if not (m > 0.0).all():
        return mu, w, 0.0  # (no bound without attenuation: keep the bins)
    D2 = np.abs(M2 - (Wj * Dj) @ Dj.T)
    D3 = np.abs(_outer_sum(w, D, 3) - _outer_sum(Wj, Dj, 3))
    T4 = _outer_sum(w, np.abs(D), 4) + _outer_sum(Wj, np.abs(Dj), 4)
    bound = (D2 * _monomial_sups(m, 2)).sum() / 2 + (D3 * _monomial_sups(m, 3)).sum() / 6
    bound += (T4 * _monomial_sups(m, 4)).sum() / 24
    return nodes, Wj, float(bound)


def reduce_nodes(w: np.ndarray, mu: np.ndarray, tol: float = NODE_TOL) -> tuple[np.ndarray, np.ndarray, float]:
    """Fewer energy nodes with a proven bound: (w', mu', bound) such that for every projection
    R >= 0 the transmission of (w', mu') differs from that of (w, mu) by at most ``bound`` <=
    ``tol`` (absolute, in I/I0).

    Adjacent bins are grouped from the lowest energy up, each group as long as the bound of its
    two-node rule (:func:`_group_rule`) stays within ``tol`` times the group's weight, so the
    bounds add up to at most ``tol`` (the weights sum to 1); a bin no group takes is kept.
    At 120 kVp (2.5 mm Al, 108 bins of 1 keV) and ``tol=1e-5``: 43 nodes.

    Parameters
    ----------
    w : numpy.ndarray
        (E,) normalised weights, energies increasing (:func:`table`).
    mu : numpy.ndarray
        (C, E) mass attenuation, cm^2/g.
    tol : float
        The bound on |I/I0 - I/I0 exact| to keep.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray, float)
        The weights (E',), attenuations (C, E') and the bound of this rule.

    Raises
    ------
    ValueError
        ``tol`` not > 0 or the shapes disagree.
    """
    tol = check_real("tol", tol, lo=0.0, lo_open=True)
    w, mu = np.asarray(w, np.float64), np.asarray(mu, np.float64)
    if mu.ndim != 2 or mu.shape[1] != len(w):
        raise ValueError(f"mu must be (C, E) for w's {len(w)} energies, got {mu.shape}")
    E, i = len(w), 0
    ws, mus, total = [], [], 0.0
    while i < E:
        best = None
        for j in range(i + 3, E + 1):  # groups of 3 bins or more (two nodes replace them)
            rule = _group_rule(w[i:j], mu[:, i:j])
            if rule[2] > tol * float(w[i:j].sum()):
                break
            best = (j,) + rule
        if best is None:
            ws.append(w[i : i + 1])
            mus.append(mu[:, i : i + 1])
            i += 1
            continue
        i, nodes, wj, b = best
        ws.append(wj)
        mus.append(nodes)
        total += b
    return np.concatenate(ws), np.concatenate(mus, axis=1), total


@lru_cache(maxsize=64)
def node_tolerance(quality: str) -> float:
    """The node bound of a ``quality`` spectrum's views: :data:`NODE_MARGIN_DB` below its
    :data:`fvr_numba.filters.BOUND_DB` (``high`` 1e-5, ``balanced`` 1e-4, ``fast`` 5.6e-4);
    :data:`NODE_TOL` for another name.

    Parameters
    ----------
    quality : str

    Returns
    -------
    float
    """
    from .filters import BOUND_DB

    if quality not in BOUND_DB:
        return NODE_TOL
    return 10.0 ** ((BOUND_DB[quality] - NODE_MARGIN_DB) / 20.0)


def nodes_table(materials: tuple, tol: float = NODE_TOL, **beam) -> tuple[np.ndarray, np.ndarray]:
    """:func:`table`'s (w, mu) of a beam on the fewer nodes of :func:`reduce_nodes` (cached; a
    beam of fewer than 3 bins as it is): what a materials DRR view sums.

    Parameters
    ----------
    materials : tuple of str
        The spectrum's channel names (keys of :data:`COMPOSITION`).
    tol : float
        The bound on |I/I0 - exact| (default :data:`NODE_TOL`).
    **beam
        :func:`table`'s ``kvp``, ``filtration``, ``detector``, ``beam`` or ``kev``.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        The weights (E',) and the mass attenuation (C, E').

    Raises
    ------
    MissingExtraError
        spekpy or xraydb is not installed.
    """
    w, mu = table(materials, **beam)
    if len(w) < 3:
        return w, mu
    w2, mu2, _ = reduce_nodes(w, mu, tol)
    return w2, mu2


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
