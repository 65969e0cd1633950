"""Channels: several pointwise functions of one volume, prepared in one pass (issue 22).

A spectrum with C channels holds the spectra of C pointwise functions ch_c(f(x)) of the volume,
computed slab by slab as the volume is read (once).  The projection is linear, so a view of any
weighted sum sum_c w_c ch_c is the weighted sum of the C interpolated slices, formed in the
frequency domain before one inverse FFT; nothing is prepared again when the weights change.

Three kinds (``prepare(...)`` keywords, checked by :func:`configure`):

* ``materials="auto"`` (a CT in Hounsfield units): channels ``("air", "soft", "bone")`` holding
  the *partial densities* rho_m(x) = w_m(HU) rho(HU) in g/cm^3.  rho(HU) is the two-line fit
  DeepDRR uses (``conv_hu_to_density`` of arcadelab/deepdrr, ``deepdrr/load_dicom.py``: fitted
  to the HU / density pairs of Schneider et al., *Phys. Med. Biol.* 45 (2000) 459-478, from
  air at -1000 HU, 0.0012 g/cm^3, to 3000 HU, 2.8 g/cm^3):
  rho = max(min(0.001029 HU + 1.030, 0.0005886 HU + 1.030), 0).  The material fractions are
  DeepDRR's thresholds (``conv_hu_to_materials_thresholding``: air <= -800 HU < soft tissue
  <= 350 HU < bone) with a linear partial-volume transition :data:`TRANSITION_HU` wide centred
  on each threshold (a voxel half air, half tissue has the mean HU of the two: it is split
  between them in proportion), so w_air + w_soft + w_bone = 1 and sum_m rho_m = rho exactly.
* ``labels=seg``: one channel per label value (those present except 0, the background, or
  ``label_values``), at most :data:`MAX_CHANNELS`; ``label_mode="mask"`` projects the indicator
  1[seg = k] (a thickness, in the spacing's length), ``"value"`` the volume's values inside k.
* ``basis=K`` (or the knots ``[v0, ..., vK-1]``): K tent functions phi_k of the value, a
  partition of unity with knots at K equally spaced values over the volume's range (values
  outside explicit knots count as the nearest end knot).  ``render(transfer=[(v, t), ...])``
  then renders the projection of t(f) for a piecewise-linear t: as sum_k w_k P[phi_k] with
  w_k = t(v_k) -- exactly t's projection when t's knots are basis knots (t is then sum_k t(v_k)
  phi_k) -- and otherwise w_k = int t phi_k / int phi_k (the lumped L2 projection of t onto the
  tents: each weight is t's average over its tent, so a feature narrower than a knot spacing
  keeps its area and is spread over the tents' resolution).

Storage: besides the spectrum of D = sum_c d_c ch_c (``data``, the *default* view: the plain
sum, d = 1; for a basis the knot values, so that D is the volume itself), C - 1 channel spectra
are stored; the remaining one (:attr:`ChannelVolume.derived`, the one of most mass) is
ch_j = (D - sum_{c != j} d_c ch_c) / d_j, formed from the slices (linear, exact up to
rounding).  C channels cost C spectra, the default view costs one slice.
"""

from __future__ import annotations

import base64
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .validate import check_real

#: Most channels a spectrum may have (prepare refuses more before allocating).
MAX_CHANNELS = 32
KINDS = ("materials", "labels", "basis")
LABEL_MODES = ("mask", "value")
MATERIALS = ("air", "soft", "bone")
#: DeepDRR's HU -> density fit (see the module docstring): (slope, intercept) below and above 0 HU.
DENSITY_LOW = (0.001029, 1.030)
DENSITY_HIGH = (0.0005886, 1.030)
#: DeepDRR's material thresholds (HU): air <= -800 < soft tissue <= 350 < bone.
AIR_SOFT_HU = -800.0
SOFT_BONE_HU = 350.0
#: Width (HU) of the linear partial-volume transition centred on each threshold.
TRANSITION_HU = 100.0


# ----------------------------------------------------------------------------- pointwise maps
def density(hu) -> np.ndarray:
    """Mass density (g/cm^3, float32) of CT numbers by DeepDRR's fit (module docstring).

    Parameters
    ----------
    hu : array_like
        Hounsfield units.

    Returns
    -------
    numpy.ndarray
        float32, the shape of ``hu``.
    """
    h = np.asarray(hu, dtype=np.float32)
    lo = h * np.float32(DENSITY_LOW[0]) + np.float32(DENSITY_LOW[1])
    hi = h * np.float32(DENSITY_HIGH[0]) + np.float32(DENSITY_HIGH[1])
    return np.maximum(np.minimum(lo, hi), np.float32(0.0))


def material_fractions(hu) -> np.ndarray:
    """(3, ...) float32 mass fractions of air, soft tissue and bone (sum 1) of CT numbers.

    Parameters
    ----------
    hu : array_like

    Returns
    -------
    numpy.ndarray
        (3,) + hu's shape: thresholds -800 and 350 HU, linear over :data:`TRANSITION_HU`.
    """
    h = np.asarray(hu, dtype=np.float32)
    half = np.float32(TRANSITION_HU / 2)
    w = np.float32(1.0 / TRANSITION_HU)
    air = np.clip((np.float32(AIR_SOFT_HU) + half - h) * w, 0.0, 1.0).astype(np.float32)
    bone = np.clip((h - np.float32(SOFT_BONE_HU) + half) * w, 0.0, 1.0).astype(np.float32)
    return np.stack([air, np.float32(1.0) - air - bone, bone])


def material_constants() -> np.ndarray:
    """The float32 constants of :func:`density` and :func:`material_fractions`, as
    :func:`fvr_numba.kernels.pointwise.materials` takes them (its order)."""
    half = np.float32(TRANSITION_HU / 2)
    return np.array(
        [
            DENSITY_LOW[0], DENSITY_LOW[1], DENSITY_HIGH[0], DENSITY_HIGH[1],
            np.float32(AIR_SOFT_HU) + half, SOFT_BONE_HU, half, np.float32(1.0 / TRANSITION_HU), 1.0, 0.0,
        ],
        dtype=np.float32,
    )  # fmt: skip


def materials_slab(hu) -> tuple[np.ndarray, np.ndarray]:
    """(the density, the partial densities of air and bone (2, ...)) of CT numbers, float32,
    in one fused pass (:mod:`fvr_numba.kernels.pointwise`): the values of :func:`density` and
    :func:`partial_densities`'s first and last, bit for bit.

    Parameters
    ----------
    hu : array_like

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
    """
    from .kernels import pointwise

    h = np.ascontiguousarray(hu, dtype=np.float32)
    rho = np.empty(h.shape, np.float32)
    ab = np.empty((2,) + h.shape, np.float32)
    pointwise.materials(h.reshape(-1), material_constants(), rho.reshape(-1), ab[0].reshape(-1), ab[1].reshape(-1))
    return rho, ab


def partial_densities(hu) -> np.ndarray:
    """(3, ...) float32 partial densities rho_air, rho_soft, rho_bone (g/cm^3); their sum is
    :func:`density` (rho_soft = rho - rho_air - rho_bone).

    Parameters
    ----------
    hu : array_like

    Returns
    -------
    numpy.ndarray
    """
    rho = density(hu)
    f = material_fractions(hu)
    air, bone = rho * f[0], rho * f[2]
    return np.stack([air, rho - air - bone, bone])


#: Bins of a basis volume's value histogram (:func:`value_histogram`).
HISTOGRAM_BINS = 256


def value_histogram(volume, knots, bins: int = HISTOGRAM_BINS) -> dict:
    """The histogram of a volume's values over ``[knots[0], knots[-1]]``: what a transfer
    function over a basis (``prepare(..., basis=K)``; its knots are ``spec.channel_meta["knots"]``)
    is drawn over -- the page's editor and ``GET /api/volumes/{id}/histogram`` use it. 16 planes
    at a time (a few MB of temporaries however large the volume; a memmap is read once).

    Parameters
    ----------
    volume : array-like (z, y, x)
        The values as the basis saw them.
    knots : sequence of float
        The basis knots, increasing.
    bins : int
        Equal bins between the first and the last knot.

    Returns
    -------
    dict
        ``counts`` (``bins`` integers), ``edges`` (``bins + 1`` floats, as :func:`numpy.histogram`
        gives them), ``below`` and ``above`` (values outside the knots: they count as the end
        knot), ``total`` (voxels).

    Raises
    ------
    ValueError
        Fewer than two knots, knots not increasing, or ``bins`` below 1.
    """
    k = [float(v) for v in knots]
    if len(k) < 2 or not all(math.isfinite(v) for v in k) or any(b <= a for a, b in zip(k, k[1:])):
        raise ValueError(f"knots must be at least two finite increasing values, got {list(knots)!r}")
    if int(bins) != bins or bins < 1:
        raise ValueError(f"bins must be a positive integer, got {bins!r}")
    lo, hi = k[0], k[-1]
    counts = np.zeros(int(bins), np.int64)
    below = above = 0
    edges = np.linspace(lo, hi, int(bins) + 1)
    for z0 in range(0, volume.shape[0], 16):
        a = np.asarray(volume[z0 : z0 + 16])
        c, edges = np.histogram(a, bins=int(bins), range=(lo, hi))
        counts += c
        below += int(np.count_nonzero(a < lo))
        above += int(np.count_nonzero(a > hi))
    return {
        "counts": counts.tolist(),
        "edges": [float(e) for e in edges],
        "below": below,
        "above": above,
        "total": int(np.prod(volume.shape)),
    }


def tents(values, knots) -> np.ndarray:
    """(K, ...) float32 tent functions of ``values`` at ``knots`` (a partition of unity; values
    outside the knots count as the nearest end knot).

    Parameters
    ----------
    values : array_like
    knots : sequence of K increasing floats

    Returns
    -------
    numpy.ndarray
    """
    v = np.asarray(values, dtype=np.float64)
    k = np.asarray(knots, dtype=np.float64)
    out = np.empty((len(k),) + v.shape, np.float32)
    for i in range(len(k)):
        y = np.zeros(len(k))
        y[i] = 1.0
        out[i] = np.interp(v, k, y)
    return out


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True, eq=False)
class ChannelSpec:
    """The checked channel keywords of one ``prepare`` (see :func:`configure`)."""

    kind: str
    labels: object = None  # array-like or path (kind "labels")
    label_mode: str = "mask"
    label_values: tuple | None = None
    basis: int | None = None  # K (knots over the value range) ...
    knots: tuple | None = None  # ... or the knots themselves


def _check_knots(basis) -> tuple:
    try:
        knots = [float(v) for v in basis]
    except (TypeError, ValueError):
        raise TypeError(f"basis must be an integer K or a sequence of knot values, got {basis!r}") from None
    if not 2 <= len(knots) <= MAX_CHANNELS:
        raise ValueError(f"basis: {len(knots)} knots, give 2 to {MAX_CHANNELS}")
    if not all(math.isfinite(v) for v in knots):
        raise ValueError("basis: the knots must be finite")
    if any(b <= a for a, b in zip(knots, knots[1:])):
        raise ValueError("basis: the knots must be strictly increasing")
    return tuple(knots)


def _check_label_values(values) -> tuple | None:
    if values is None:
        return None
    try:
        vals = list(values)
    except TypeError:
        raise TypeError(f"label_values must be a sequence of integers or None, got {values!r}") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in vals):
        raise TypeError(f"label_values must be integers, got {values!r}")
    if not vals or len(set(vals)) != len(vals):
        raise ValueError("label_values must be distinct label values, at least one")
    if len(vals) > MAX_CHANNELS:
        raise ValueError(f"label_values: {len(vals)} labels, more than {MAX_CHANNELS} channels")
    return tuple(int(v) for v in vals)


def configure(materials=None, labels=None, label_mode="mask", label_values=None, basis=None, **context):
    """Check ``prepare``'s channel keywords (``context``: its ``units``, ``bone``,
    ``background`` and ``shading``) -> a :class:`ChannelSpec`, or None for a plain spectrum.

    Parameters
    ----------
    materials : None or "auto"
    labels : None, an integer array (z, y, x) or a label file's path
    label_mode : "mask" or "value"
    label_values : None or a sequence of integers
    basis : None, an integer K or a sequence of knots
    **context
        ``units``, ``bone``, ``background``, ``shading`` as given to ``prepare``.

    Returns
    -------
    ChannelSpec or None

    Raises
    ------
    TypeError, ValueError
        A bad keyword (named), two kinds at once, materials without CT numbers, channels with
        a background, bone map or shading.
    """
    if label_mode not in LABEL_MODES:
        raise ValueError(f"label_mode must be one of {LABEL_MODES}, got {label_mode!r}")
    given = [k for k, v in (("materials", materials), ("labels", labels), ("basis", basis)) if v is not None]
    if labels is None and (label_values is not None or label_mode != "mask"):
        raise ValueError("label_mode and label_values apply to labels=: give a label map")
    if not given:
        return None
    if len(given) > 1:
        raise ValueError(f"give one of materials, labels or basis, not {' and '.join(given)}")
    refused = [k for k in ("background", "bone") if context.get(k) is not None]
    if context.get("shading"):
        refused.append("shading")
    if refused:
        raise ValueError(f"{given[0]}: channels cannot be combined with {', '.join(refused)}")
    if materials is not None:
        if not isinstance(materials, str) or materials != "auto":
            raise ValueError(f"materials must be None or 'auto', got {materials!r}")
        if context.get("units") != "hu":
            raise ValueError("materials='auto' needs a CT in Hounsfield units: pass units='hu'")
        return ChannelSpec("materials")
    if labels is not None:
        if not (isinstance(labels, (str, Path)) or hasattr(labels, "__fspath__") or hasattr(labels, "shape")):
            labels = np.asarray(labels)
        return ChannelSpec(
            "labels", labels=labels, label_mode=label_mode, label_values=_check_label_values(label_values)
        )
    if isinstance(basis, (int, np.integer)) and not isinstance(basis, (bool, np.bool_)):
        if not 2 <= basis <= MAX_CHANNELS:
            raise ValueError(f"basis must be from 2 to {MAX_CHANNELS} (channels), got {basis}")
        return ChannelSpec("basis", basis=int(basis))
    if isinstance(basis, (str, bool, np.bool_, float)):
        raise TypeError(f"basis must be an integer K or a sequence of knot values, got {basis!r}")
    return ChannelSpec("basis", knots=_check_knots(basis))


# ----------------------------------------------------------------------------- binding
def _open_labels(labels, shape):
    if isinstance(labels, (str, Path)) or hasattr(labels, "__fspath__"):
        from . import io as fio

        labels, _ = fio.read_volume(labels)
    if not hasattr(labels, "shape") or not hasattr(labels, "dtype"):
        labels = np.asarray(labels)
    if tuple(labels.shape) != tuple(shape):
        raise ValueError(f"labels: shape {tuple(labels.shape)} is not the volume's {tuple(shape)}")
    dt = np.dtype(labels.dtype)
    if dt.kind not in "iub":
        raise TypeError(f"labels must hold integers (a label map), got {dt}")
    return labels


def _slabs(n, step=16):
    for z0 in range(0, n, step):
        yield z0, min(n, z0 + step)


def _label_counts(labels) -> dict:
    counts = {}
    for z0, z1 in _slabs(labels.shape[0]):
        v, c = np.unique(np.asarray(labels[z0:z1]), return_counts=True)
        for a, b in zip(v.tolist(), c.tolist()):
            counts[int(a)] = counts.get(int(a), 0) + int(b)
    return counts


def _range(volume) -> tuple[float, float]:
    lo, hi = math.inf, -math.inf
    for z0, z1 in _slabs(volume.shape[0]):
        a = np.asarray(volume[z0:z1])
        lo, hi = min(lo, float(a.min())), max(hi, float(a.max()))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("volume contains NaN or Inf values; replace them before preparing")
    return lo, hi


def _too_many(n: int, what: str, need_bytes) -> None:
    if n > MAX_CHANNELS:
        need = "" if need_bytes is None else f" (they would need about {need_bytes(n) / 2**30:.1f} GiB to prepare)"
        raise ValueError(f"{what}: {n} channels, more than {MAX_CHANNELS}{need}")


def bind(cs: ChannelSpec, volume, need_bytes=None) -> ChannelVolume:
    """The volume seen through its channels (:class:`ChannelVolume`), for the streaming
    ``prepare``: labels opened and checked, label values found, basis knots fixed.

    Parameters
    ----------
    cs : ChannelSpec
    volume : array-like (z, y, x)
    need_bytes : callable(C) -> int, optional
        Bytes a C-channel preparation would need (for the message refusing more than
        :data:`MAX_CHANNELS`).

    Returns
    -------
    ChannelVolume

    Raises
    ------
    TypeError, ValueError
        Labels of another shape or not integers, more than :data:`MAX_CHANNELS` channels, no
        label to make a channel of, a constant volume for ``basis=K``.
    """
    if not hasattr(volume, "shape") or not hasattr(volume, "__getitem__"):
        volume = np.asarray(volume)
    shape = tuple(int(n) for n in volume.shape)
    if cs.kind == "materials":
        return ChannelVolume(volume, cs, list(MATERIALS), [1.0, 1.0, 1.0], derived=1)
    if cs.kind == "labels":
        labels = _open_labels(cs.labels, shape)
        counts = _label_counts(labels)
        values = cs.label_values
        if values is None:
            values = tuple(sorted(v for v in counts if v != 0))
            _too_many(len(values), "labels", need_bytes)
            if not values:
                raise ValueError("labels: the label map has no label but the background 0")
        mass = [counts.get(v, 0) for v in values]
        return ChannelVolume(
            volume, cs, [str(v) for v in values], [1.0] * len(values), int(np.argmax(mass)), labels, values
        )
    knots = cs.knots
    if knots is None:
        lo, hi = _range(volume)
        if not hi > lo:
            raise ValueError("basis: the volume is constant (no value range to place knots on)")
        knots = tuple(float(v) for v in np.linspace(lo, hi, cs.basis))
    # the tent of most mass (weighted by its knot) is the derived one: a histogram of the values
    mass = _tent_mass(volume, knots)
    score = [abs(k) * m for k, m in zip(knots, mass)]
    names = [f"{v:.6g}" for v in knots]
    if len(set(names)) != len(names):
        names = [f"t{i}" for i in range(len(knots))]
    return ChannelVolume(volume, cs, names, list(knots), int(np.argmax(score)), knots=knots)


def _tent_mass(volume, knots) -> list:
    mass = np.zeros(len(knots))
    for z0, z1 in _slabs(volume.shape[0]):
        t = tents(np.asarray(volume[z0:z1]), knots)
        mass += t.reshape(len(knots), -1).sum(axis=1)
    return mass.tolist()


class ChannelVolume:
    """A volume seen through its C channels, read slab by slab (``shape``, ``dtype`` float32,
    slicing along z returns D = sum_c d_c ch_c): what ``prepare`` transforms as its data, and
    :meth:`read_all`, D and the stored channels from one read of the input."""

    def __init__(self, volume, cs, names, default, derived, labels=None, values=None, knots=None):
        self._volume = volume
        self.kind = cs.kind
        self.label_mode = cs.label_mode
        self.names = tuple(names)
        self.default = tuple(float(d) for d in default)
        self.derived = int(derived)
        self._labels = labels
        self.values = None if values is None else tuple(int(v) for v in values)
        self.knots = None if knots is None else tuple(float(v) for v in knots)
        self.shape = tuple(int(n) for n in volume.shape)
        self.dtype = np.dtype(np.float32)
        self.ndim = 3
        #: the channels stored as arrays besides D (all but the derived one), in file order
        self.stored = tuple(c for c in range(len(self.names)) if c != self.derived)

    def _channels(self, key) -> np.ndarray:
        """The channels of a basis or label volume (materials: :func:`materials_slab`)."""
        f = np.asarray(self._volume[key])
        if self.kind == "basis":
            return tents(f, self.knots)
        seg = np.asarray(self._labels[key])
        out = np.empty((len(self.values),) + f.shape, np.float32)
        for i, v in enumerate(self.values):
            ind = seg == v
            out[i] = f * ind if self.label_mode == "value" else ind
        return out

    def read_all(self, z0: int, z1: int) -> tuple[np.ndarray, np.ndarray]:
        """(D, the stored channels (C - 1, ...)) of planes [z0, z1), float32, one read."""
        if self.kind == "materials":  # D = rho = the sum; soft tissue is the derived channel (bind)
            return materials_slab(self._volume[z0:z1])
        ch = self._channels(slice(z0, z1))
        d = np.tensordot(np.asarray(self.default, np.float32), ch, axes=1).astype(np.float32)
        return d, ch[list(self.stored)]

    def __getitem__(self, key):
        if self.kind == "materials":  # D is the density: the channels are not needed (pass 0)
            return density(np.asarray(self._volume[key]))
        return self.read_all(key.start or 0, key.stop if key.stop is not None else self.shape[0])[0]

    def meta(self) -> dict:
        """What the spectrum file records (JSON): names, kind, default weights, the derived
        channel and the kind's parameters."""
        m = {"kind": self.kind, "names": list(self.names), "default": list(self.default), "derived": self.derived}
        if self.kind == "materials":
            m["calibration"] = {
                "density_low": list(DENSITY_LOW),
                "density_high": list(DENSITY_HIGH),
                "thresholds_hu": [AIR_SOFT_HU, SOFT_BONE_HU],
                "transition_hu": TRANSITION_HU,
                "source": "DeepDRR conv_hu_to_density / conv_hu_to_materials_thresholding (Schneider et al. 2000)",
            }
        elif self.kind == "labels":
            m.update(label_mode=self.label_mode, label_values=list(self.values))
        else:
            m["knots"] = list(self.knots)
        return m


# ----------------------------------------------------------------------------- rendering
def check_meta(meta, name="spectrum") -> dict:
    """A spectrum header's ``channels`` object, checked (ValueError otherwise)."""
    try:
        names = [str(n) for n in meta["names"]]
        default = [float(d) for d in meta["default"]]
        derived = int(meta["derived"])
        kind = meta["kind"]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{name}: bad channels object in the header") from None
    C = len(names)
    if kind not in KINDS or not 1 <= C <= MAX_CHANNELS or len(default) != C or not 0 <= derived < C:
        raise ValueError(f"{name}: bad channels object in the header")
    if default[derived] == 0.0:
        raise ValueError(f"{name}: bad channels object in the header")
    if meta.get("tails") is not None:
        try:
            _check_tails(meta["tails"], C)
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{name}: bad channel tails in the header") from None
    return meta


def matrix(meta) -> np.ndarray:
    """(C, S) float64: channel c = sum_i A[c, i] stored_i, stored = (D, the stored channels)."""
    C = len(meta["names"])
    j = int(meta["derived"])
    d = np.asarray(meta["default"], np.float64)
    stored = [c for c in range(C) if c != j]
    A = np.zeros((C, 1 + len(stored)))
    A[j, 0] = 1.0 / d[j]
    for i, c in enumerate(stored):
        A[c, 1 + i] = 1.0
        A[j, 1 + i] = -d[c] / d[j]
    return A


def resolve_weights(meta, weights, name="weights") -> np.ndarray:
    """(C,) float64 weights from a mapping of channel names (str) or indices (int) to numbers
    (missing channels weigh 0), or a sequence of C numbers.

    Parameters
    ----------
    meta : dict
        The spectrum's channels object.
    weights : mapping or sequence
    name : str
        How the caller spells the parameter in messages.

    Returns
    -------
    numpy.ndarray

    Raises
    ------
    TypeError, ValueError
        Unknown channel names or indices, non-finite weights, a sequence of the wrong length.
    """
    names = list(meta["names"])
    C = len(names)
    w = np.zeros(C)
    if isinstance(weights, dict):
        for k, v in weights.items():
            if isinstance(k, str):
                if k not in names:
                    raise ValueError(f"{name}: unknown channel {k!r} (the channels are {', '.join(names)})")
                i = names.index(k)
            elif isinstance(k, (int, np.integer)) and not isinstance(k, (bool, np.bool_)):
                if not -C <= k < C:
                    raise ValueError(f"{name}: channel index {k} out of range (there are {C} channels)")
                i = int(k) % C
            else:
                raise TypeError(f"{name}: channel keys are names or indices, got {k!r}")
            w[i] = check_real(f"{name}[{k!r}]", v)
        return w
    if isinstance(weights, (str, bytes)) or not hasattr(weights, "__len__"):
        raise TypeError(f"{name} must be a mapping of channel names or indices to numbers, got {weights!r}")
    if len(weights) != C:
        raise ValueError(f"{name}: {len(weights)} weights for {C} channels")
    return np.array([check_real(name, v) for v in weights])


def check_transfer(transfer, name="transfer") -> tuple[np.ndarray, np.ndarray]:
    """(v, t) float64 arrays of a piecewise-linear transfer function given as (v, t) pairs
    (at least two, v finite and strictly increasing, t finite)."""
    try:
        pts = [(float(a), float(b)) for a, b in transfer]
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of (value, weight) pairs, got {transfer!r}") from None
    if len(pts) < 2:
        raise ValueError(f"{name}: give at least two (value, weight) knots")
    v = np.array([p[0] for p in pts])
    t = np.array([p[1] for p in pts])
    if not (np.isfinite(v).all() and np.isfinite(t).all()):
        raise ValueError(f"{name}: knots and weights must be finite")
    if np.any(np.diff(v) <= 0):
        raise ValueError(f"{name}: the knots' values must be strictly increasing (sorted, distinct)")
    return v, t


def transfer_weights(meta, transfer, name="transfer") -> np.ndarray:
    """(K,) weights of the basis tents rendering transfer function ``transfer`` (module
    docstring: t at the knots when t's knots are basis knots, else t's average over each tent).

    Raises
    ------
    TypeError, ValueError
        A bad transfer function, or a spectrum prepared without ``basis``.
    """
    if meta is None or meta.get("kind") != "basis":
        raise ValueError(f"{name} needs a volume prepared with basis= (tent channels)")
    v, t = check_transfer(transfer, name)
    knots = np.asarray(meta["knots"], np.float64)
    on = np.all(np.isclose(v[:, None], knots[None, :], rtol=0, atol=1e-9 * max(1.0, np.ptp(knots))).any(axis=1))
    if on:
        return np.interp(knots, v, t)
    # lumped L2: w_k = int t phi_k / int phi_k, on a fine grid over each tent's support
    w = np.empty(len(knots))
    for k in range(len(knots)):
        a = knots[max(k - 1, 0)]
        b = knots[min(k + 1, len(knots) - 1)]
        x = np.linspace(a, b, 4097)
        phi = tents(x, knots)[k].astype(np.float64)
        tx = np.interp(x, v, t)
        w[k] = np.trapezoid(tx * phi, x) / np.trapezoid(phi, x)
    return w


# ----------------------------------------------------------------------------- the views' FFT tails
#: Views of the tail Grams: the axis views' (aliasing.tail_grams: six axis views, two pixel
#: parities), then the oblique views' phase envelope's (aliasing.envelope_grams: three projections,
#: four pairs of periods).  Files from before the envelope hold the first 12 only (read as such).
TAIL_VIEWS = 24
_AXIS_TAIL_VIEWS = 12


def pack_tails(GX, GE, ladder, data_tail, target_db, alias_db, oblique_db) -> dict:
    """The channel metadata's ``tails`` object from :func:`fvr_numba.aliasing.tail_grams` over
    the S stored arrays (D first) for the tails of ``ladder`` (those below D's, ``data_tail``):
    the Grams' upper triangles as little-endian float64, base64 (``gram``: GX, then GE per
    tail), with what :func:`view_tail` compares them to (``target_db``: the preset's bound less
    prepare's margin, ``alias_db``: D's aliasing prediction, ``oblique_db``)."""
    out = {"data": float(data_tail), "ladder": [float(t) for t in ladder]}
    if not out["ladder"]:  # nothing below D's tail: every view takes it
        return out
    S = GX.shape[-1]
    iu = np.triu_indices(S)
    stack = np.concatenate([GX[None], GE], axis=0)[..., iu[0], iu[1]]
    out.update(
        arrays=int(S),
        target_db=float(target_db),
        alias_db=None if alias_db is None or not math.isfinite(alias_db) else float(alias_db),
        oblique_db=float(oblique_db),
        gram=base64.b64encode(np.ascontiguousarray(stack, "<f8").tobytes()).decode("ascii"),
    )
    return out


@functools.lru_cache(maxsize=16)
def _unpack(gram: str, T: int, S: int) -> tuple[np.ndarray, np.ndarray]:
    flat = np.frombuffer(base64.b64decode(gram.encode("ascii"), validate=True), "<f8")
    iu = np.triu_indices(S)
    n = len(iu[0])
    V = next((v for v in (TAIL_VIEWS, _AXIS_TAIL_VIEWS) if flat.size == (T + 1) * v * n), None)
    if V is None or not np.all(np.isfinite(flat)):
        raise ValueError("bad tail Grams")
    full = np.zeros((T + 1, V, S, S))
    full[..., iu[0], iu[1]] = flat.reshape(T + 1, V, n)
    full[..., iu[1], iu[0]] = flat.reshape(T + 1, V, n)
    full.setflags(write=False)
    return full[0], full[1:]


def _check_tails(tails, C: int) -> None:
    ladder = [float(t) for t in tails["ladder"]]
    data = float(tails["data"])
    if not (math.isfinite(data) and data >= 0 and all(math.isfinite(t) and 0 <= t < data for t in ladder)):
        raise ValueError("bad tails")
    if ladder != sorted(set(ladder)):
        raise ValueError("bad tails")
    if ladder:
        S = int(tails["arrays"])
        if S != C:  # D and the C - 1 stored channels
            raise ValueError("bad tails")
        float(tails["target_db"]), float(tails["oblique_db"])
        _unpack(tails["gram"], len(ladder), S)


#: :func:`combination_db` trusts a combination's quadratic forms where its exact image's energy
#: is at least this fraction of (sum_i |c_i| ||X P_i||)^2 (else the terms cancel to within the
#: Grams' rounding: None, the caller's safe tail).
COND_MIN = 1e-3


def combination_db(GE: np.ndarray, GX: np.ndarray, c) -> float | None:
    """:func:`fvr_numba.aliasing.axis_tail_db` of the combination sum_i c_i a_i from the matrices
    of :func:`fvr_numba.aliasing.tail_grams` for one tail (GE (V, S, S), GX (V, S, S)): 10 log10
    of the worst over the views of c^T GE c / c^T GX c (-inf for a zero combination); None
    where the terms cancel (the combination's exact energy below :data:`COND_MIN` of the
    terms', where the Grams' rounding could decide it).

    Parameters
    ----------
    GE, GX : numpy.ndarray
    c : array_like
        (S,) coefficients of the arrays.

    Returns
    -------
    float or None
    """
    c = np.asarray(c, np.float64)
    num = np.einsum("vij,i,j->v", GE, c, c)
    den = np.einsum("vij,i,j->v", GX, c, c)
    norms = np.sqrt(np.maximum(np.einsum("vii->vi", GX), 0.0))
    scale = (norms @ np.abs(c)) ** 2
    live = scale > 0
    if not np.any(live):
        return -math.inf
    if np.any(den[live] < COND_MIN * scale[live]):
        return None
    worst = float(np.max(np.maximum(num[live], 0.0) / den[live]))
    return 10.0 * math.log10(worst) if worst > 0 else -math.inf


def _db_sum(*dbs) -> float:
    e = sum(10.0 ** (d / 10.0) for d in dbs if d is not None and math.isfinite(d))
    return 10.0 * math.log10(e) if e > 0 else -math.inf


def view_tail(meta, coefs, fallback: float) -> float:
    """The FFT tail of a channel view whose outputs are the rows of ``coefs`` (outputs x stored
    arrays, :func:`matrix` combined with the weights): for each output the smallest tail of the
    spectrum's ladder whose prediction for that output's own projections (exact by linearity,
    :func:`combination_db`), with D's aliasing, keeps the bound as prepare
    keeps D's; the largest over the outputs.  ``fallback`` (D's tail) where the metadata has no
    tails (older files, a fixed tail, D's tail already the preset's), where no ladder tail keeps
    an output's bound, or where an output's terms cancel.

    Parameters
    ----------
    meta : dict or None
        The spectrum's channels object.
    coefs : array_like
        (outputs, S) coefficients of the stored arrays.
    fallback : float

    Returns
    -------
    float
    """
    tails = None if meta is None else meta.get("tails")
    if not tails or not tails["ladder"]:
        return float(fallback)
    ladder = [float(t) for t in tails["ladder"]]
    S = int(tails["arrays"])
    GX, GE = _unpack(tails["gram"], len(ladder), S)
    A = np.atleast_2d(np.asarray(coefs, np.float64))
    if A.shape[1] != S:
        return float(fallback)
    target, alias, obl = float(tails["target_db"]), tails["alias_db"], float(tails["oblique_db"])
    worst = 0
    for c in A:
        if not np.any(c != 0):
            continue  # a zero output: any tail
        k = 0
        while k < len(ladder):
            db = combination_db(GE[k], GX, c)
            if db is not None and _db_sum(alias, db + obl) <= target:
                break
            if db is None:
                return float(fallback)
            k += 1
        if k == len(ladder):
            return float(fallback)
        worst = max(worst, k)
    return ladder[worst]


def channel_tails(meta, fallback: float) -> dict:
    """Each channel's own view tail (:func:`view_tail` of its row of :func:`matrix`), by name."""
    A = matrix(meta)
    return {n: view_tail(meta, A[c][None], fallback) for c, n in enumerate(meta["names"])}
