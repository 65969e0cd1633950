"""Views of a spectrum with channels (:mod:`fvr_numba.channels`): weights, transfer functions,
channel images and materials DRRs, checked once per :class:`fvr_numba.rendering.Renderer`.

Every output is a linear combination of the stored arrays' slices (D and the C - 1 stored
channels, :func:`fvr_numba.channels.matrix`): the slices are interpolated two arrays per pass
of the slice kernel (:func:`fvr_numba.kernels.slice._extract` with its second spectrum, the
filter weights shared) with the combination's coefficients, summed in the frequency domain,
and inverted by one (batched) inverse FFT.  The channel arrays carry no adaptive marks: their
slices take the large filter everywhere (as ``adaptive=False``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import channels as ch
from . import extraction as ex
from . import polychromatic as poly

#: The Renderer options this module reads (with their defaults).
OPTIONS = {
    "channels": False,
    "weights": None,
    "transfer": None,
    "kev": None,
    "kvp": None,
    "filtration": None,
    "detector": None,
    "beam": None,
}
_POLY = ("kvp", "filtration", "detector", "beam")


@dataclass(frozen=True)
class ChannelPlan:
    """What a Renderer renders of a spectrum's channels: ``M`` (outputs x stored arrays), the
    coefficients of each output image; ``images`` True for (C, H, W); ``beam`` the (w, mu) of
    a materials DRR (:func:`fvr_numba.polychromatic.nodes_table`: a tube's or a user's
    spectrum on fewer energy nodes, within :func:`fvr_numba.polychromatic.node_tolerance` of
    the exact sum for every projection), or None."""

    M: np.ndarray
    images: bool = False
    beam: tuple | None = None

    @property
    def arrays(self) -> int:
        """Stored arrays whose slices are interpolated."""
        return int(np.count_nonzero(np.any(self.M != 0, axis=0)))


def _beam(spec, o):
    meta = spec.channel_meta
    if o["mu_water"] is not None:
        raise ValueError("mu_water: a materials DRR takes per-material attenuation: give kev= or kvp= instead")
    if o["kev"] is not None and (o["kvp"] is not None or o["beam"] is not None):
        raise ValueError(f"give kev or {'kvp' if o['kvp'] is not None else 'beam'}, not both")
    if o["kvp"] is not None and o["beam"] is not None:
        raise ValueError("give kvp or beam, not both")
    det = "energy" if o["detector"] is None else o["detector"]
    if det not in poly.DETECTORS:
        raise ValueError(f"detector must be one of {poly.DETECTORS}, got {o['detector']!r}")
    mats = tuple(meta["names"])
    tol = poly.node_tolerance(spec.quality)  # 40 dB below the spectrum's own bound
    if o["kvp"] is not None:  # the tube's bins on fewer nodes, within tol of the exact sum
        return poly.nodes_table(
            mats, tol, kvp=poly.check_kvp(o["kvp"]), filtration=poly.check_filtration(o["filtration"]), detector=det
        )
    if o["filtration"] is not None:
        raise ValueError("filtration applies to a tube spectrum: give kvp= too")
    if o["beam"] is not None:
        return poly.nodes_table(mats, tol, detector=det, beam=poly.check_beam(o["beam"]))
    from .drr import DEFAULT_KEV, mu_water_at

    kev = DEFAULT_KEV if o["kev"] is None else o["kev"]
    mu_water_at(kev)  # the range check of today's kev (30 .. 200 keV)
    return poly.table(mats, kev=float(kev), detector=det)


def check(spec, o: dict, lights, ambient) -> ChannelPlan | None:
    """The channel plan of a Renderer's options ``o`` (None: the plain path renders ``data``).

    Raises
    ------
    TypeError, ValueError
        A bad option (named), an option the spectrum's channels do not allow, or two that
        exclude each other.
    """
    meta = spec.channel_meta
    if o["channels"] not in (False, True):
        raise TypeError(f"channels must be True or False, got {o['channels']!r}")
    given = [k for k in ("channels", "weights", "transfer") if o[k] not in (None, False)]
    if len(given) > 1:
        raise ValueError(f"give one of channels, weights or transfer, not {' and '.join(given)}")
    poly_given = [k for k in _POLY if o[k] is not None]
    if poly_given and not o["drr"]:
        raise ValueError(f"{poly_given[0]} applies to DRRs: pass drr=True")
    if o["kev"] is not None and not o["drr"]:
        raise ValueError("kev applies to DRRs: pass drr=True")
    if (given or (o["drr"] and spec.channel_kind == "materials")) and (lights or ambient is not None):
        raise ValueError(f"{(given or ['drr'])[0]} renders channels: lights and ambient cannot be used with it")
    if o["drr"] and spec.channel_kind == "materials":
        if given:
            raise ValueError(f"{given[0]} cannot be used with a materials DRR (drr=True)")
        return ChannelPlan(ch.matrix(meta), beam=_beam(spec, o))
    if poly_given:
        raise ValueError(f"{poly_given[0]} needs a materials spectrum (prepare with units='hu', materials='auto')")
    if not given:
        return None
    if o["channels"]:
        return ChannelPlan(np.ones((1, 1)) if meta is None else ch.matrix(meta), images=True)
    if meta is None:
        raise ValueError(f"{given[0]} needs a spectrum with channels (prepare with materials=, labels= or basis=)")
    if o["drr"]:
        raise ValueError(f"{given[0]} cannot be used with drr=True")
    w = ch.resolve_weights(meta, o["weights"]) if o["weights"] is not None else ch.transfer_weights(meta, o["transfer"])
    return ChannelPlan((w @ ch.matrix(meta))[None, :])


def stored_arrays(spec) -> list:
    """[(array, scale)] of the stored arrays: D, then the stored channels in index order."""
    out = [(spec.data, spec.scale)]
    if spec.channel_meta is not None:
        C, j = len(spec.channel_meta["names"]), int(spec.channel_meta["derived"])
        for c in range(C):
            if c != j:
                out.append((spec.channel_data[f"ch{c}"], float(spec.channel_meta["scales"][f"ch{c}"])))
    return out


def channel_view_plan(plan, n: int):
    """``plan`` with ``n`` output channels and no lights (what the channel extraction fills)."""
    z = np.zeros(n)
    terms = [replace(t, l0=np.zeros(n)) for t in plan.terms]
    return replace(plan, nch=n, amb=np.ones(n), cgrad=z, lu=z, lw=z, vl=z, terms=terms)


def extractor(cp: ChannelPlan, cancel_error=RuntimeError):
    """An ``extract(spec, plan, adaptive, unrolled, cancelled)`` for :func:`rendering._execute`:
    the slices of ``cp``'s outputs, (rows, cols, outputs) complex64, with the counts and unit;
    ``cancel_error`` is raised when ``cancelled()`` turns true."""

    def extract(spec, plan, adaptive, unrolled, cancelled):
        M = cp.M
        n = M.shape[0]
        arrs = stored_arrays(spec)
        cols = [i for i in range(M.shape[1]) if np.any(M[:, i] != 0)]
        k = int(spec.encoding.exponent)
        z = np.zeros(n)
        total = np.zeros((plan.rows, plan.cols, n), np.complex64)
        c = np.zeros(3, dtype=np.int64)
        for term in plan.terms:
            ea = plan.ea if term.phase == 1.0 else plan.ea * term.phase
            for p in range(0, len(cols), 2):
                if cancelled is not None and cancelled():
                    raise cancel_error("the render was cancelled")
                i = cols[p]
                j = cols[p + 1] if p + 1 < len(cols) else None
                a, sa = arrs[i]
                b, sb = arrs[j] if j is not None else (a[:1], 1.0)
                out = np.empty((plan.rows, plan.cols, n), dtype=np.complex64)
                # the pair's coefficients as the kernel's ambient and |grad| terms (no marks)
                mi = np.ascontiguousarray(M[:, i], np.float64)
                mj = z if j is None else np.ascontiguousarray(M[:, j], np.float64)
                counts = ex.extract(
                    spec, a, b, j is not None, math.ldexp(1.0 / sa, -k), math.ldexp(1.0 / sb, -k), plan,
                    term.shift, ea, plan.eb, False, unrolled, term.c0, term.c1, (mi, mj, z, z, z, z), out,
                )  # fmt: skip
                c += counts.sum(axis=0)
                total += out
        return total, c, k

    return extract


def finish(img: np.ndarray, cp: ChannelPlan) -> np.ndarray:
    """The returned image of ``cp`` from the (H, W[, n]) float32 render."""
    if cp.beam is None and not cp.images:
        return img
    stack = img[None] if img.ndim == 2 else np.ascontiguousarray(np.moveaxis(img, 2, 0))
    if cp.beam is not None:
        w, mu = cp.beam
        return poly.transmission(stack, w, mu)
    return stack
