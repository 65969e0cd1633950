"""Zarr arrays and OME-Zarr images (zarr v2 and v3 stores, directories or zipped).

Needs zarr-python 3.1 (``pip install 'zarr>=3,<3.2'``, or ``.venv/bin/pip install -e '.[zarr]'``
in the project's folder; zarr 3.2+ needs Python 3.12).  What is read:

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
that fails to decode (when it is read).

Bounds (the service reads uploads here): a zipped store is opened like every other archive
(:func:`~fvr_numba.io.open_zip`: at most :data:`~fvr_numba.io.MAX_ZIP_ENTRIES` entries, each
member inflated with a bound); a metadata member may declare at most
:data:`MAX_METADATA_BYTES`, a chunk member at most its chunk's (or shard's) own bytes plus a
sixteenth and 64 KiB; an array may have at most :data:`MAX_CHUNKS` chunks (its declared shape
over its chunk shape, refused before any is looked up) and an OME image at most
:data:`MAX_DATASETS` levels; every compressor decodes at most to its chunk's size
(:mod:`~fvr_numba.io._codecs`; codecs that cannot be bounded are refused by name).

Missing chunks: zarr writes no chunk that is all fill value (zarr-python 3's default), so a
sparse volume legitimately lacks some -- most, for a small object in fine chunks -- and they read
as the fill value; ``meta["missing_chunks"]`` (of ``meta["chunks"]``) counts them, so a record
can say so.  No fraction of them is refused for itself; a store is refused when it is *surely*
wrong: every chunk is missing (nothing to render), or some are and the array's folder holds
other files instead (``0/0/0`` where the chunks are named ``0.0.0``: a ``dimension_separator``
or chunk key encoding that does not match the files, which would otherwise render blank), or
some are and the array declares no fill value (zarr v2's ``fill_value: null``: their voxels are
undefined).

Messages name the store by the ``name`` it is given (an upload's file name), never by the
path it is read from.
"""

from __future__ import annotations

import itertools
import math
import os
import threading
import zipfile
from pathlib import Path

import numpy as np

from ..errors import UnsupportedFormatError, VolumeError, VolumeTooLargeError
from ._common import DEFAULT_MAX_VOXELS, Header, _bound, _finish, _spacing, name_label, open_zip

#: Metadata files that mark a zarr node (v2 and v3).
ZARR_KEYS = ("zarr.json", ".zgroup", ".zarray")
#: Every metadata file name (the ones a zipped store's member cap :data:`MAX_METADATA_BYTES` is for).
METADATA_KEYS = ZARR_KEYS + (".zattrs", ".zmetadata")
#: Most bytes a metadata member of a zipped store may declare.
MAX_METADATA_BYTES = 4 << 20
#: Most chunks an array may have (its declared shape over its chunk shape; sharded: inner chunks).
MAX_CHUNKS = 1 << 15
#: Most levels (``datasets``) an OME multiscale image may list.
MAX_DATASETS = 32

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
            "reading zarr needs the zarr package: pip install 'zarr>=3,<3.2' (or, in the project's folder, "
            ".venv/bin/pip install -e '.[zarr]')"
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
        except (KeyError, IndexError, VolumeError):
            raise
        except Exception as exc:  # codec errors come in many types
            text = str(exc).replace(str(getattr(self._store, "path", "\0")), self._what)[:300]
            raise VolumeError(f"{self._what}: a chunk could not be read ({type(exc).__name__}: {text})") from None
        # the axes left in `out` are the sliced ones, in the zarr array's order
        kept = [a for a, k in zip(self._order, key) if isinstance(k, slice)]
        perm = [sorted(kept).index(a) for a in kept]
        return np.transpose(out, perm) if perm != sorted(perm) else out

    def __array__(self, dtype=None, copy=None):
        out = self[:, :, :]
        return out.astype(dtype) if dtype is not None else out

    def __repr__(self):
        return f"LazyVolume(shape={self.shape}, dtype={self.dtype}, of {self._what})"


def _label(name) -> str:
    """How messages name the store: the last part of its name, printable, at most 60 characters."""
    return name_label(str(name))[1:-1]


def _zip_store_class():
    from zarr.storage import ZipStore

    class GuardedZipStore(ZipStore):
        """A read-only :class:`zarr.storage.ZipStore` over :func:`~fvr_numba.io.open_zip`, each
        member's declared size capped before it is read (module doc)."""

        def __init__(self, path, what: str, cap: int):
            super().__init__(path, mode="r")
            self.what, self.cap = what, int(cap)

        def _sync_open(self):
            if self._is_open:
                raise ValueError("store is already open")
            self._lock = threading.RLock()
            self._zf = open_zip(self.path, self.what)
            self._is_open = True

        def _get(self, key, prototype, byte_range=None):
            if not self._is_open:
                self._sync_open()
            try:
                info = self._zf.getinfo(key)
            except KeyError:
                return None
            meta = key.rsplit("/", 1)[-1] in METADATA_KEYS
            cap = MAX_METADATA_BYTES if meta else self.cap
            if info.file_size > cap:
                kind = "metadata member" if meta else "member"
                raise VolumeError(
                    f"{self.what}: {kind} {name_label(key)} declares {info.file_size:,} bytes, more than the "
                    f"{cap:,} it may hold"
                )
            data = self._zf.read(info)
            if byte_range is not None:
                start, stop = _byte_range(byte_range, len(data))
                data = data[start:stop]
            return prototype.buffer.from_bytes(data)

    return GuardedZipStore


def _byte_range(req, size: int) -> tuple[int, int]:
    from zarr.abc.store import OffsetByteRequest, RangeByteRequest, SuffixByteRequest

    if isinstance(req, RangeByteRequest):
        return req.start, req.end
    if isinstance(req, OffsetByteRequest):
        return req.offset, size
    if isinstance(req, SuffixByteRequest):
        return max(0, size - req.suffix), size
    raise TypeError(f"unexpected byte range {req!r}")


def _open(path, what: str, cap: int):
    zarr = _zarr()
    p = Path(path)
    store, sub = None, ""
    try:
        if p.is_dir():
            node = zarr.open(str(p), mode="r")
        else:
            with open_zip(p, what) as zf:
                root = _zip_root(zf.namelist())
            if root is None:
                raise VolumeError(f"{what}: the zip holds no zarr store (no zarr.json, .zgroup or .zarray)")
            store, sub = _zip_store_class()(str(p), what, cap), root
            node = zarr.open(store, mode="r", path=sub) if sub else zarr.open(store, mode="r")
    except VolumeError:
        raise
    except Exception as exc:
        raise VolumeError(f"{what}: unreadable zarr metadata ({type(exc).__name__}: {_scrub(exc, p, what)})") from None
    return node, store


def _scrub(exc, path: Path, what: str) -> str:
    """An exception's text without the path the store is read from (an upload's temp file)."""
    text = str(exc)
    for s in sorted({str(path), str(path.resolve()), path.as_posix(), path.name}, key=len, reverse=True):
        if s:
            text = text.replace(s, what)
    return text[:300]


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
    if len(datasets) > MAX_DATASETS:
        raise VolumeError(f"{what}: OME multiscale lists {len(datasets):,} datasets (levels), more than {MAX_DATASETS}")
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


def _candidates(node, array, what: str, meta: dict) -> list:
    """[(name, array, order, fixed, spacing)]: the node's array, the OME levels or the group's 3D array."""
    if _is_array(node):
        return [("", node, (0, 1, 2), {}, None)]
    attrs = dict(node.attrs)
    ms = _ome_multiscales(attrs)
    if ms is not None and array is None:
        meta["ome_version"] = str((attrs.get("ome") or {}).get("version") or ms[0].get("version") or "")
        return _levels(node, ms, what)
    try:
        names = [array] if array is not None else sorted(k for k, v in node.arrays())
    except Exception as exc:
        raise VolumeError(f"{what}: unreadable zarr group ({type(exc).__name__})") from None
    arrays = []
    for n in names:
        try:
            a = node[n]
        except Exception:
            raise VolumeError(f"{what}: no array {str(n)[:60]!r} in the store") from None
        if _is_array(a) and (array is not None or a.ndim == 3):  # a named array's ndim is checked below
            arrays.append((n, a, (0, 1, 2), {}, None))
    if len(arrays) != 1:
        listed = ", ".join(names[:20]) or "none"
        raise VolumeError(f"{what}: give array=NAME: the group holds {len(arrays)} 3D arrays ({listed})")
    return arrays


def _pick(sizes: list, level, max_voxels: int, what: str) -> int:
    if level is not None:
        if not isinstance(level, (int, np.integer)) or not 0 <= level < len(sizes):
            raise VolumeError(f"{what}: level must be 0..{len(sizes) - 1}, got {level!r}")
        if sizes[level] > max_voxels:
            raise VolumeTooLargeError(
                f"{what}: level {level} has {sizes[level]:,} voxels, more than the limit of {max_voxels:,}"
            )
        return int(level)
    fits = [i for i, n in enumerate(sizes) if n <= max_voxels]
    if not fits:
        raise VolumeTooLargeError(
            f"{what}: {sizes[0]:,} voxels is more than the limit of {max_voxels:,}"
            + (f" at every one of its {len(sizes)} levels" if len(sizes) > 1 else "")
        )
    return fits[0]


def _chunk_bytes(arr) -> tuple[int, int]:
    """(the chunks' count, the most bytes a stored chunk -- or shard -- member may declare)."""
    shape, inner = tuple(int(n) for n in arr.shape), tuple(int(n) for n in arr.chunks)
    count = math.prod(-(-n // max(c, 1)) for n, c in zip(shape, inner))
    outer = tuple(int(n) for n in (arr.shards or inner))
    raw = math.prod(outer) * np.dtype(arr.dtype).itemsize
    index = 16 * math.prod(o // max(c, 1) for o, c in zip(outer, inner)) + 4 if arr.shards else 0
    return count, raw + raw // 16 + index + (64 << 10)


def _stored_keys(arr, root: Path, store) -> set[str]:
    """The files the store holds under the array's own folder, relative to it."""
    prefix = str(arr.path).strip("/")
    if store is not None:  # a zipped store: its member names
        pre = prefix + "/" if prefix else ""
        return {n[len(pre) :] for n in store._zf.namelist() if n.startswith(pre) and not n.endswith("/")}
    base = root / prefix if prefix else root
    out = set()
    for dirpath, _dirs, files in os.walk(base):
        rel = Path(dirpath).relative_to(base).as_posix()
        out.update(f if rel == "." else f"{rel}/{f}" for f in files)
    return out


def _missing(arr, root: Path, store, count: int, what: str) -> int:
    """The chunks the store lacks (counted in chunks; a sharded array's missing shards count all
    their chunks), refused as the module doc says."""
    outer = tuple(int(n) for n in (arr.shards or arr.chunks))
    grid = [range(-(-int(n) // max(o, 1))) for n, o in zip(arr.shape, outer)]
    try:
        expected = {arr.metadata.encode_chunk_key(c) for c in itertools.product(*grid)}
        stored = _stored_keys(arr, root, store)
    except OSError as exc:
        raise VolumeError(
            f"{what}: the store's chunks cannot be listed ({exc.strerror or type(exc).__name__})"
        ) from None
    per = count // max(len(expected), 1)
    missing = len(expected - stored) * per
    if not missing:
        return 0
    others = sorted(k for k in stored - expected if k.rsplit("/", 1)[-1] not in METADATA_KEYS)
    if missing == count or others:
        example = next(iter(sorted(expected)))
        seen = (
            f"; it holds {len(others):,} other files, e.g. {name_label(others[0].replace('/', '|'))}" if others else ""
        )
        raise VolumeError(
            f"{what}: {missing:,} of the array's {count:,} chunks are not in the store (the first is named "
            f"{example[:40]!r}{seen}): a dimension_separator or chunk key encoding that does not match the files?"
        )
    if arr.metadata.zarr_format == 2 and arr.metadata.fill_value is None:
        raise VolumeError(
            f"{what}: {missing:,} of the array's {count:,} chunks are missing and it declares no fill value, "
            "so their voxels are undefined"
        )
    return missing


def read_zarr(
    path,
    *,
    name: str | None = None,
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
    name : str, optional
        How messages name the store (an upload's file name); default the path's name.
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
        ``format`` ("zarr"), ``spacing``, ``dtype``, ``zarr_format``, ``chunks`` (the array's),
        ``missing_chunks`` (those the store lacks, read as the fill value), and for OME-Zarr
        ``ome_version``, ``level``, ``levels`` (every level's shape).

    Raises
    ------
    VolumeError
        Unreadable or unusable metadata, no 3D array, bad axes, more than :data:`MAX_CHUNKS`
        chunks or :data:`MAX_DATASETS` levels, a member over its cap, a codec that cannot be
        bounded, missing chunks beyond the module doc's rule, a chunk that fails to decode or
        decodes past its size.
    VolumeTooLargeError
        The chosen (or every) level has more voxels than ``max_voxels``.
    """
    from ._codecs import bounded_array

    what = _label(name if name is not None else Path(path).name)
    max_voxels = int(max_voxels)
    node, store = _open(path, what, 8 * max_voxels + (32 << 20))
    meta = {"format": "zarr"}
    candidates = _candidates(node, array, what, meta)
    if "ome_version" not in meta and candidates[0][1].ndim != 3:
        raise VolumeError(f"{what}: a volume needs 3 axes, the array has {candidates[0][1].ndim}")
    sizes = [int(np.prod([a.shape[o] for o in order])) for _, a, order, _, _ in candidates]
    pick = _pick(sizes, level, max_voxels, what)
    name_, arr, order, fixed, sp = candidates[pick]
    _check_array(arr, what)
    count, cap = _chunk_bytes(arr)
    if count > MAX_CHUNKS:
        raise VolumeError(
            f"{what}: the array is stored in {count:,} chunks, more than {MAX_CHUNKS:,}; "
            "store it in fewer, larger chunks (e.g. 64 x 64 x 64)"
        )
    arr = bounded_array(arr, what)
    if store is not None:
        store.cap = cap
    vol = LazyVolume(arr, order, fixed, what=what, store=store)
    if min(vol.shape) < 2:
        raise VolumeError(f"{what}: a volume needs at least 2 voxels per axis, got {vol.shape}")
    if spacing is not None:
        sp = _spacing(spacing, what)
    elif sp is not None:
        sp = _spacing(sp, what, "OME scale")
    else:
        sp = (1.0, 1.0, 1.0)
    meta.update(
        {
            "spacing": sp,
            "dtype": str(vol.dtype),
            "zarr_format": int(arr.metadata.zarr_format),
            "chunks": count,
            "missing_chunks": _missing(arr, Path(path), store, count, what),
        }
    )
    if "ome_version" in meta:
        meta.update(
            {"level": pick, "levels": [list(int(a.shape[o]) for o in order) for _, a, order, _, _ in candidates]}
        )
    if name_:
        meta["array"] = name_
    if not lazy:
        return _finish(np.asarray(vol), what), meta
    return vol, meta


def zarr_header(
    path,
    *,
    name: str | None = None,
    array: str | None = None,
    level: int | None = None,
    max_voxels: int = DEFAULT_MAX_VOXELS,
    spacing=None,
    lazy: bool = False,
):
    """A zarr store's metadata, checked as :func:`read_zarr` checks it (no chunk is read; the
    store's listing is, to count missing chunks).

    Parameters
    ----------
    path : str or Path
        A store directory or a zip holding one.
    name : str, optional
        How messages name the store.
    array : str, optional
        The array inside a group.
    level : int, optional
        The OME level; default the finest that fits ``max_voxels``.
    max_voxels : int
        The most voxels accepted.
    spacing : tuple of float, optional
        Replaces the OME spacing (checked).
    lazy : bool
        Whether the volume would be read lazily (then only the chunks in flight are held).

    Returns
    -------
    Header
        The (z, y, x) shape and dtype of the level that would be read; ``read_bytes``: the
        volume and its C-order copy (none when lazy), the checks, and the chunks zarr decodes
        at once (16 of them, stored and decoded).

    Raises
    ------
    VolumeError, VolumeTooLargeError
        As :func:`read_zarr`.
    """
    vol, _meta = read_zarr(path, name=name, array=array, level=level, max_voxels=max_voxels, spacing=spacing)
    _count, cap = _chunk_bytes(vol._arr)
    raw = math.prod(int(n) for n in (vol._arr.shards or vol._arr.chunks)) * vol.dtype.itemsize
    flight = 16 * (cap + 2 * raw)
    if lazy:
        return Header(vol.shape, vol.dtype, int(flight + (4 << 20)))
    return Header(vol.shape, vol.dtype, _bound(vol.nbytes, vol.size, 2, floats=vol.dtype.kind == "f", extra=flight))
