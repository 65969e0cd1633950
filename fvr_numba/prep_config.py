"""One preparation's settings, validated once: :func:`configure` -> :class:`Config`.

``prepare``'s public keywords become a frozen :class:`Config`; the passes
(:mod:`fvr_numba.prep_passes`) read nothing else.  A few fields have no public keyword (the
benchmarks' and tests' knobs): another large filter or FFT tail than the preset's, no filter
upgrade, marks computed even where render would not use them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from . import channels as _channels
from . import drr, filters
from ._compat import progress_caller
from .filters import Filter
from .prep_plan import Budgets
from .validate import check_real, check_spacing

#: Default adaptive tolerance per quality (dB, relative to the volume's energy), see eq. 16.
ADAPTIVE_DB = MappingProxyType({"fast": -22.0, "balanced": -45.0, "high": -65.0})
STORAGE = ("float16", "float32", "auto")
#: The keys ``prepare`` writes into ``spec.info`` itself (a caller's ``info`` may not use them).
RESERVED_INFO = frozenset(
    {
        "hd_max",
        "threshold",
        "small_weight",
        "grad",
        "marked_fraction",
        "marks",
        "units",
        "hu_offset",
        "bone",
        "storage",
        "filter_choice",
        "prepare",
        "threshold_stored",
        "exponent",
        "encoding",
        "tail",
        "channels",
    }
)
#: Largest caller's ``info`` (bytes of JSON): it goes into the spectrum file's header.
MAX_INFO_BYTES = 64 << 10
_DEFAULT = object()


@dataclass(frozen=True)
class Config:
    """What one preparation does (see :func:`fvr_numba.preparation.prepare` for the meaning of
    the public fields).

    ``filter`` is the large filter (the preset's unless given), ``upgrade`` the stronger one
    prepare may switch to for a volume whose aliasing error is predicted too close to the
    bound (None: never), ``tail`` the smallest FFT tail (``tail_fixed``: exactly it; else
    prepare widens it where content at the faces needs it), ``bound_db`` the
    accuracy the preset promises, ``adaptive_db`` the resolved tolerance (None: no adaptive
    filter), ``marks`` "auto" (marks only where render uses them) or "always", ``progress`` a
    ``(done, total, stage)`` callable or None, ``info`` the caller's provenance (JSON text).
    """

    quality: str
    filter: Filter
    upgrade: Filter | None
    tail: float
    bound_db: float
    shading: bool
    storage: str
    background: object
    adaptive_db: float | None
    spacing: tuple
    path: Path | None
    units: str | None
    bone: tuple | None
    budgets: Budgets
    marks: str = "auto"
    channels: object = None  # a channels.ChannelSpec, or None
    tail_fixed: bool = False
    progress: object = None
    info_json: str = "{}"

    @property
    def info(self) -> dict:
        """A fresh copy of the caller's provenance."""
        return json.loads(self.info_json)


def _check_background(background):
    if background is None or (isinstance(background, str) and background == "edge"):
        return background
    if isinstance(background, str):
        raise ValueError(f"background must be None, 'edge' or a number, got {background!r}")
    return check_real("background", background)


def _check_adaptive(adaptive_db, quality):
    if isinstance(adaptive_db, str):
        if adaptive_db != "auto":
            raise ValueError(f"adaptive_db must be 'auto', a number of dB (< 0) or None, got {adaptive_db!r}")
        return ADAPTIVE_DB[quality]
    if adaptive_db is None:
        return None
    return check_real("adaptive_db", adaptive_db, hi=0.0)


def _check_info(info) -> str:
    if info is None:
        return "{}"
    if not isinstance(info, dict):
        raise TypeError(f"info must be a dict (JSON-able provenance) or None, got {type(info).__name__}")
    bad = sorted(k for k in info if not isinstance(k, str))
    if bad:
        raise TypeError(f"info: keys must be strings, got {bad[0]!r}")
    clash = sorted(set(info) & RESERVED_INFO)
    if clash:
        raise ValueError(f"info: {', '.join(map(repr, clash))} {'is' if len(clash) == 1 else 'are'} prepare's own key")
    try:
        text = json.dumps(info, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"info must be JSON-able (strings, numbers, lists, dicts): {exc}") from None
    if len(text) > MAX_INFO_BYTES:
        raise ValueError(f"info: {len(text)} bytes of JSON, more than {MAX_INFO_BYTES}")
    return text


def _check_path(path):
    if path is None:
        return None
    if not isinstance(path, (str, Path)) and not hasattr(path, "__fspath__"):
        raise TypeError(f"path must be a file path or None, got {type(path).__name__}")
    p = Path(path)
    if not p.parent.is_dir():
        raise ValueError(f"path: the folder of {p.name!r} does not exist")
    return p


def _check_drr(units, bone, background):
    u = drr.check_units(units)
    b = drr.check_bone(bone)
    if u is None and b is not None:
        raise ValueError("bone= maps CT numbers: it needs units='hu'")
    if u is not None and background is not None:
        raise ValueError("background is fixed by units='hu' (air, -1000 HU, projects to zero): leave it None")
    return u, b


def configure(
    *,
    quality: str = "balanced",
    shading: bool = False,
    storage: str = "auto",
    background=None,
    adaptive_db="auto",
    spacing=(1.0, 1.0, 1.0),
    progress=None,
    path=None,
    units=None,
    bone=None,
    info=None,
    budgets: Budgets | None = None,
    filter: Filter | None = None,
    tail: float | None = None,
    upgrade=_DEFAULT,
    marks: str = "auto",
    materials=None,
    labels=None,
    label_mode: str = "mask",
    label_values=None,
    basis=None,
) -> Config:
    """Validate ``prepare``'s settings once.

    Parameters
    ----------
    quality, shading, storage, background, adaptive_db, spacing, progress, path, units, bone, info, budgets
        As :func:`fvr_numba.preparation.prepare` (``progress`` in any accepted form).
    materials, labels, label_mode, label_values, basis
        The channels (:func:`fvr_numba.channels.configure`).
    filter : Filter or None
        Another large filter than the preset's (e.g. :func:`fvr_numba.filters.kaiser_bessel`).
    tail : float or None
        This FFT tail exactly (default: the preset's, widened where the volume needs it).
    upgrade : Filter or None
        The stronger filter to switch to where the aliasing prediction asks for it; default the
        preset's (:data:`fvr_numba.filters.UPGRADE`) with the preset's filter, none with a
        custom one.
    marks : {"auto", "always"}
        "always" computes the adaptive marks even where render would not use them.

    Returns
    -------
    Config

    Raises
    ------
    TypeError, ValueError
        A setting of the wrong type or value (named).
    """
    preset = filters.make_filter(quality)  # TypeError / ValueError for a bad quality
    if storage not in STORAGE:
        raise ValueError(f"storage must be one of {STORAGE}, got {storage!r}")
    if not isinstance(shading, (bool, np.bool_)):
        raise TypeError(f"shading must be True or False, got {shading!r}")
    tol_db = _check_adaptive(adaptive_db, quality)
    sp = check_spacing(spacing)
    prog = progress_caller(progress, "prepare", "fraction_stage")
    bg = _check_background(background)
    units, bone = _check_drr(units, bone, background)
    chans = _channels.configure(
        materials, labels, label_mode, label_values, basis, units=units, bone=bone, background=bg, shading=shading
    )
    if budgets is None:
        budgets = Budgets()
    elif not isinstance(budgets, Budgets):
        raise TypeError(f"budgets must be a preparation.Budgets or None, got {type(budgets).__name__}")
    if filter is not None and not isinstance(filter, Filter):
        raise TypeError(f"filter must be a filters.Filter or None, got {type(filter).__name__}")
    flt = preset if filter is None else filter
    if upgrade is _DEFAULT:
        upgrade = filters.upgrade_filter(quality) if filter is None else None
    if upgrade is not None and (not isinstance(upgrade, Filter) or upgrade.sigma != flt.sigma):
        raise ValueError("upgrade must be None or a filters.Filter of the same zero padding as the filter")
    if upgrade == flt:
        upgrade = None
    tail_fixed = tail is not None
    tail = filters.PRESETS[quality].tail if tail is None else check_real("tail", tail, lo=0.0)
    if marks not in ("auto", "always"):
        raise ValueError(f"marks must be 'auto' or 'always', got {marks!r}")
    return Config(
        quality=quality,
        filter=flt,
        upgrade=upgrade,
        tail=float(tail),
        bound_db=float(filters.BOUND_DB.get(quality, -40.0)),
        shading=bool(shading),
        storage=storage,
        background=bg,
        adaptive_db=tol_db,
        spacing=sp,
        path=_check_path(path),
        units=units,
        bone=bone,
        budgets=budgets,
        marks=marks,
        channels=chans,
        tail_fixed=tail_fixed,
        progress=prog,
        info_json=_check_info(info),
    )
