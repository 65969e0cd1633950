"""Zarr arrays and OME-Zarr images (zarr v2 and v3 stores, directories or zipped).

Needs the optional ``zarr`` extra (``pip install 'fvr-numba[zarr]'``; zarr-python 3.1 on Python
3.11).  What is read:

* a store holding one 3D array (``x.zarr/.zarray`` or ``x.zarr/zarr.json`` of an array node);
* a group with arrays: the one named by ``array=``, or the only 3D one;
* an **OME-Zarr** image, version 0.4 (``multiscales`` in the group's ``.zattrs``, zarr v2) or 0.5
  (``multiscales`` under the ``ome`` key of ``zarr.json``, zarr v3): its ``axes`` name the
  spatial axes ``z``, ``y``, ``x`` (in any order: the reader puts them in numpy order z, y, x);
  time and channel axes must have length 1; each dataset's ``coordinateTransformations`` scale
  (times the multiscale's own, if any) and the axes' units (converted to mm) give the spacing.
  The level read is the finest whose voxel count fits ``max_voxels`` (or ``level=``).

A zipped store (the way a store travels as one upload) may have the store at its root or in one
folder (``x.zarr/…`` as ``zip -r`` makes it).  The array is returned **lazily**
(:class:`LazyVolume`: shape, dtype, slicing, ``np.asarray``), so the streaming ``prepare`` reads
it chunk by chunk; ``read_zarr(..., lazy=False)`` (what :func:`~fvr_numba.io.read_volume` asks
for unless told ``lazy=True``) reads it whole and checks it like every other reader.  Bad input raises
:class:`~fvr_numba.io.VolumeError` before any voxel is read: unreadable or contradictory
metadata, a declared shape over the limits, OME axes that are not three spatial ones, a chunk
that fails to decode (when it is read).  Chunks missing from the store are zarr's fill value
(zarr writes no chunk that is all fill value); ``meta["missing_chunks"]`` counts them.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import UnsupportedFormatError, VolumeError, VolumeTooLargeError
from ._common import DEFAULT_MAX_VOXELS, _finish, _spacing

#: Metadata files that mark a zarr node (v2 and v3).
ZARR_KEYS = ("zarr.json", ".zgroup", ".zarray")

#: OME-NGFF space units (https://ngff.openmicroscopy.org/0.4/#axes-md) in mm.
_UNIT_MM = {
    "angstrom": 1e-7,
    "attometer": 1e-15,
    "centimeter": 10.0,
    "decimeter": 100.0,
    "exameter": 1e21,
    "femtometer": 1e-12,
    "foot": 304.8,
    "gigameter": 1e12,
    "hectometer": 1e5,
    "inch": 25.4,
    "kilometer": 1e6,
    "megameter": 1e9,
    "meter": 1e3,
    "micrometer": 1e-3,
    "mile": 1.609344e6,
    "millimeter": 1.0,
    "nanometer": 1e-6,
    "parsec": 3.0857e19,
    "petameter": 1e18,
    "picometer": 1e-9,
    "terameter": 1e15,
    "yard": 914.4,
    "yoctometer": 1e-21,
    "yottameter": 1e27,
    "zeptometer": 1e-18,
    "zettameter": 1e24,
}
_DTYPES = "?bBhHiIlLqQefd"


def _zarr():
    try:
        import zarr
    except ImportError:  # pragma: no cover - depends on the environment
        raise UnsupportedFormatError(
            "reading zarr needs the optional 'zarr' package: pip install 'fvr-numba[zarr]'"
        ) from None
    return zarr


def _zip_root(names) -> str | None:
    """The folder of a zip's member list that holds a zarr store ("" for its root), or None."""
    roots = []
    for n in names:
        parts = n.rstrip("/").split("/")
        if parts[-1] in ZARR_KEYS:
            roots.append("/".join(parts[:-1]))
    if not roots:
        return None
    return min(roots, key=lambda r: (r.count("/") if r else -1, len(r)))


def is_zarr_dir(path) -> bool:
    """Whether a directory is a zarr store (it holds ``zarr.json``, ``.zgroup`` or ``.zarray``).

    Parameters
    ----------
    path : str or Path
        The directory.

    Returns
    -------
    bool
    """
    p = Path(path)
    return p.is_dir() and any((p / k).is_file() for k in ZARR_KEYS)


def is_zarr_zip(zf: zipfile.ZipFile) -> bool:
    """Whether an open zip holds a zarr store, at its root or in one folder.

    Parameters
    ----------
    zf : zipfile.ZipFile
        The open archive (only its member names are read).

    Returns
    -------
    bool
    """
    return _zip_root(zf.namelist()) is not None


class LazyVolume:
    """A zarr array seen as a (z, y, x) volume: ``shape``, ``dtype``, ``ndim``, basic slicing
    (read on demand, decode errors as :class:`VolumeError`) and ``np.asarray``.

    ``order`` is the zarr array's axis index of z, y and x; ``fixed`` maps the other (length-1)
    axes to index 0.
    """

    def __init__(self, arr, order=(0, 1, 2), fixed=(), what="zarr store", store=None):
        self._arr = arr
        self._order = tuple(order)
        self._fixed = dict(fixed)
        self._what = what
        self._store = store  # kept open (a ZipStore) as long as the view lives
        self.shape = tuple(int(arr.shape[a]) for a in self._order)
        self.dtype = np.dtype(arr.dtype)
        self.ndim = 3
        self.size = int(np.prod(self.shape))
        self.nbytes = self.size * self.dtype.itemsize

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, key):
        if not isinstance(key, tuple):
            key = (key,)
        if any(k is Ellipsis or k is None for k in key) or len(key) > 3:
            raise IndexError("a LazyVolume takes up to three ints or slices")
        key = key + (slice(None),) * (3 - len(key))
        full = [slice(None)] * self._arr.ndim
        for a, i in self._fixed.items():
            full[a] = i
        for k, a in zip(key, self._order):
            if not isinstance(k, (slice, int, np.integer)):
                raise IndexError("a LazyVolume takes ints or slices")
            full[a] = k
        try:
            out = np.asarray(self._arr[tuple(full)])
        except (KeyError, IndexError):
            raise
        except Exception as exc:  # codec errors come in many types
            raise VolumeError(f"{self._what}: a chunk could not be read ({type(exc).__name__}: {exc})") from None
        # the axes left in `out` are the sliced ones, in the zarr array's order
        kept = [a for a, k in zip(self._order, key) if isinstance(k, slice)]
        perm = [sorted(kept).index(a) for a in kept]
        return np.transpose(out, perm) if perm != sorted(perm) else out

    def __array__(self, dtype=None, copy=None):
        out = self[:, :, :]
        return out.astype(dtype) if dtype is not None else out

    def __repr__(self):
        return f"LazyVolume(shape={self.shape}, dtype={self.dtype}, of {self._what})"


def _open(path, what: str):
    zarr = _zarr()
    p = Path(path)
    store, sub = None, ""
    try:
        if p.is_dir():
            node = zarr.open(str(p), mode="r")
        else:
            try:
                with zipfile.ZipFile(p) as zf:
                    root = _zip_root(zf.namelist())
            except (zipfile.BadZipFile, OSError) as exc:
                raise VolumeError(f"{what}: not a zarr store or a zipped one ({exc})") from None
            if root is None:
                raise VolumeError(f"{what}: the zip holds no zarr store (no zarr.json, .zgroup or .zarray)")
            from zarr.storage import ZipStore

            store, sub = ZipStore(str(p), mode="r"), root
            node = zarr.open(store, mode="r", path=sub) if sub else zarr.open(store, mode="r")
    except VolumeError:
        raise
    except Exception as exc:
        raise VolumeError(f"{what}: unreadable zarr metadata ({type(exc).__name__}: {exc})") from None
    return node, store


def _is_array(node) -> bool:
    return hasattr(node, "shape") and hasattr(node, "dtype") and not hasattr(node, "members")


def _ome_multiscales(attrs) -> list | None:
    if "ome" in attrs and isinstance(attrs["ome"], dict) and "multiscales" in attrs["ome"]:
        return attrs["ome"]["multiscales"]
    if "multiscales" in attrs:
        return attrs["multiscales"]
    return None


def _scale_of(transforms, ndim: int, what: str) -> np.ndarray:
    scale = np.ones(ndim)
    for t in transforms or ():
        if not isinstance(t, dict):
            raise VolumeError(f"{what}: a coordinateTransformation is not an object")
        if t.get("type") == "scale":
            s = t.get("scale")
            if not isinstance(s, list) or len(s) != ndim:
                raise VolumeError(f"{what}: a scale transformation needs {ndim} values, got {s!r}")
            try:
                s = np.asarray(s, dtype=np.float64)
            except (TypeError, ValueError):
                raise VolumeError(f"{what}: scale values must be numbers, got {t.get('scale')!r}") from None
            if not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise VolumeError(f"{what}: scale values must be finite and positive, got {t.get('scale')!r}")
            scale = scale * s
        elif t.get("type") not in ("translation", "identity"):
            raise VolumeError(f"{what}: unsupported coordinateTransformation {t.get('type')!r}")
    return scale


def _axes(axes, ndim: int, what: str):
    """(zarr axis of z, y, x), {other axis: 0}, the spatial axes' unit factors to mm."""
    if not isinstance(axes, list) or len(axes) != ndim:
        raise VolumeError(f"{what}: OME 'axes' must list the array's {ndim} axes, got {axes!r}")
    names, where, fixed, units = [], {}, {}, {}
    for i, ax in enumerate(axes):
        if isinstance(ax, str):  # OME 0.3 wrote plain names
            ax = {"name": ax}
        if not isinstance(ax, dict) or not isinstance(ax.get("name"), str):
            raise VolumeError(f"{what}: OME axis {i} has no name ({ax!r})")
        name = ax["name"].lower()
        names.append(name)
        kind = ax.get("type", "space" if name in "zyx" else None)
        if kind == "space":
            if name not in ("z", "y", "x") or name in where:
                raise VolumeError(f"{what}: spatial axes must be z, y and x once each, got {[a for a in names]}")
            where[name] = i
            unit = ax.get("unit")
            if unit is not None and unit not in _UNIT_MM:
                raise VolumeError(f"{what}: unknown space unit {unit!r} on axis {name}")
            units[name] = _UNIT_MM.get(unit, 1.0)
        else:
            fixed[i] = 0
    if set(where) != {"z", "y", "x"}:
        raise VolumeError(f"{what}: an OME image needs spatial axes z, y and x, got {names}")
    return tuple(where[a] for a in "zyx"), fixed, tuple(units[a] for a in "zyx")


def _levels(group, ms, what: str):
    """[(array, order, fixed, spacing)] of a multiscale, finest first as listed."""
    if not isinstance(ms, list) or not ms or not isinstance(ms[0], dict):
        raise VolumeError(f"{what}: OME 'multiscales' must be a non-empty list")
    m = ms[0]
    datasets = m.get("datasets")
    if not isinstance(datasets, list) or not datasets:
        raise VolumeError(f"{what}: OME multiscale has no datasets")
    out = []
    for d in datasets:
        if not isinstance(d, dict) or not isinstance(d.get("path"), str):
            raise VolumeError(f"{what}: an OME dataset has no path")
        try:
            arr = group[d["path"]]
        except Exception:
            raise VolumeError(f"{what}: OME dataset {d['path']!r} is missing from the store") from None
        if not _is_array(arr):
            raise VolumeError(f"{what}: OME dataset {d['path']!r} is not an array")
        order, fixed, units = _axes(m.get("axes"), arr.ndim, what)
        for a in fixed:
            if arr.shape[a] != 1:
                raise VolumeError(
                    f"{what}: axis {m['axes'][a]} has length {arr.shape[a]}; "
                    "only one time point and one channel can be rendered"
                )
        scale = _scale_of(d.get("coordinateTransformations"), arr.ndim, what)
        scale = scale * _scale_of(m.get("coordinateTransformations"), arr.ndim, what)
        spacing = tuple(float(scale[o] * u) for o, u in zip(order, units))
        out.append((d["path"], arr, order, fixed, spacing))
    return out


def _check_array(arr, what: str) -> None:
    dt = np.dtype(arr.dtype)
    if dt.kind not in "biuf" or dt.char not in _DTYPES:
        raise VolumeError(f"{what}: dtype {dt} is not a real number type")


def read_zarr(
    path,
    *,
    array: str | None = None,
    level: int | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    spacing=None,
    lazy: bool = True,
):
    """Read a zarr array or OME-Zarr image as a (z, y, x) volume.

    Parameters
    ----------
    path : str or Path
        A store directory (``x.zarr``) or a zip file holding one.
    array : str, optional
        The array's path inside a group (for a group with several 3D arrays).
    level : int, optional
        The OME multiscale level (0 = finest); default the finest that fits ``max_voxels``.
    max_voxels : int
        Largest volume accepted; checked from the metadata before anything is read.
    spacing : (dz, dy, dx), optional
        Overrides the spacing of the OME metadata (default 1 mm for a plain array).
    lazy : bool
        Return a :class:`LazyVolume` (read chunk by chunk) instead of a numpy array.

    Returns
    -------
    volume : LazyVolume or numpy.ndarray
    meta : dict
        ``format`` ("zarr"), ``spacing``, ``dtype``, ``zarr_format``, and for OME-Zarr
        ``ome_version``, ``level``, ``levels`` (every level's shape), ``missing_chunks``.

    Raises
    ------
    VolumeError
        Unreadable or unusable metadata, no 3D array, bad axes, a chunk that fails to decode.
    VolumeTooLargeError
        The chosen (or every) level has more voxels than ``max_voxels``.
    """
    what = Path(path).name
    node, store = _open(path, what)
    meta = {"format": "zarr"}
    if _is_array(node):
        candidates = [("", node, (0, 1, 2), {}, None)]
    else:
        attrs = dict(node.attrs)
        ms = _ome_multiscales(attrs)
        if ms is not None and array is None:
            candidates = _levels(node, ms, what)
            meta["ome_version"] = str((attrs.get("ome") or {}).get("version") or ms[0].get("version") or "")
        else:
            try:
                names = [array] if array is not None else sorted(k for k, v in node.arrays())
            except Exception as exc:
                raise VolumeError(f"{what}: unreadable zarr group ({exc})") from None
            arrays = []
            for n in names:
                try:
                    a = node[n]
                except Exception:
                    raise VolumeError(f"{what}: no array {n!r} in the store") from None
                if _is_array(a) and (array is not None or a.ndim == 3):  # a named array's ndim is checked below
                    arrays.append((n, a, (0, 1, 2), {}, None))
            if len(arrays) != 1:
                listed = ", ".join(names) or "none"
                raise VolumeError(f"{what}: give array=NAME: the group holds {len(arrays)} 3D arrays ({listed})")
            candidates = arrays
    if "ome_version" not in meta and candidates[0][1].ndim != 3:
        raise VolumeError(f"{what}: a volume needs 3 axes, the array has {candidates[0][1].ndim}")
    sizes = [int(np.prod([a.shape[o] for o in order])) for _, a, order, _, _ in candidates]
    if level is not None:
        if not isinstance(level, (int, np.integer)) or not 0 <= level < len(candidates):
            raise VolumeError(f"{what}: level must be 0..{len(candidates) - 1}, got {level!r}")
        pick = int(level)
        if sizes[pick] > max_voxels:
            raise VolumeTooLargeError(
                f"{what}: level {pick} has {sizes[pick]:,} voxels, more than the limit of {max_voxels:,}"
            )
    else:
        fits = [i for i, s in enumerate(sizes) if s <= max_voxels]
        if not fits:
            raise VolumeTooLargeError(
                f"{what}: {sizes[0]:,} voxels is more than the limit of {max_voxels:,}"
                + (f" at every one of its {len(sizes)} levels" if len(sizes) > 1 else "")
            )
        pick = fits[0]
    name, arr, order, fixed, sp = candidates[pick]
    _check_array(arr, what)
    vol = LazyVolume(arr, order, fixed, what=what, store=store)
    if min(vol.shape) < 2:
        raise VolumeError(f"{what}: a volume needs at least 2 voxels per axis, got {vol.shape}")
    if spacing is not None:
        sp = _spacing(spacing, what)
    elif sp is not None:
        sp = _spacing(sp, what, "OME scale")
    else:
        sp = (1.0, 1.0, 1.0)
    try:
        expected = int(arr.nchunks)
        present = int(arr.nchunks_initialized)
    except Exception:
        expected = present = 0
    meta.update(
        {
            "spacing": sp,
            "dtype": str(vol.dtype),
            "zarr_format": int(arr.metadata.zarr_format),
            "missing_chunks": max(expected - present, 0),
        }
    )
    if "ome_version" in meta:
        meta.update(
            {"level": pick, "levels": [list(int(a.shape[o]) for o in order) for _, a, order, _, _ in candidates]}
        )
    if name:
        meta["array"] = name
    if not lazy:
        return _finish(np.asarray(vol), what), meta
    return vol, meta
