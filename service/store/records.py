"""A volume's record: the persisted fields (``<id>.json``), how they are read back, and what a
client is shown.

:class:`Record`'s fields are exactly what is saved; what only lives while the server runs (the
progress of a running preparation, the queue position, whether the volume was deleted
meanwhile) is the store's (:class:`~fvr_numba.service.store.jobs.Progress`) and is passed to
:meth:`Record.public`.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from copy import deepcopy
from dataclasses import dataclass, field, fields

import fvr_numba as fvr

ID_RE = re.compile(r"^[0-9a-f]{24}$")
ID_PATTERN = ID_RE.pattern

#: The stages ``fvr.prepare`` reports through its progress callback.
PREPARE_STAGES = ("transform", "marks", "gradient", "encode", "done")
#: The largest default view side (pixels) a volume may have: its diagonal at one pixel per
#: smallest spacing.  The core renders nothing larger (``fvr.render``'s size limit), so a
#: spacing beyond it is absurd (e.g. 1e-320 mm beside 1 mm), not merely anisotropic.
MAX_DEFAULT_SIDE = 8192
#: The voxel spacings (mm) a record may have: a picometre to a thousand kilometres.
SPACING_RANGE = (1e-9, 1e9)


def _spacing_text(spacing) -> str:
    return ",".join(f"{float(v):.6g}" for v in spacing)


def geometry(shape, spacing) -> dict:
    """A volume's derived geometry, checked: finite, and a default view the core can render.

    Parameters
    ----------
    shape : sequence of 3 int
        (z, y, x), each at least 1.
    spacing : sequence of 3 float
        (dz, dy, dx) in mm, each within :data:`SPACING_RANGE`.

    Returns
    -------
    dict
        ``extent`` (mm per axis, z, y, x), ``diagonal`` (mm), ``pixel_size`` (mm: the
        smallest spacing, the default view's) and ``default_size`` ([rows, columns]: the
        diagonal at that pixel size, :func:`fvr_numba.default_size`).

    Raises
    ------
    TypeError
        ``shape`` or ``spacing`` is not three numbers.
    ValueError
        A spacing out of range, or one that makes the extent overflow or the default view
        larger than :data:`MAX_DEFAULT_SIDE` (the message names ``spacing``).
    """
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) != 3
        or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in shape)
    ):
        raise TypeError(f"shape must be three positive integers (z, y, x), got {shape!r}")
    if (
        not isinstance(spacing, (list, tuple))
        or len(spacing) != 3
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in spacing)
    ):
        raise TypeError(f"spacing must be three numbers (dz, dy, dx), got {spacing!r}")
    sp = [float(v) for v in spacing]
    lo, hi = SPACING_RANGE
    if not all(math.isfinite(v) and lo <= v <= hi for v in sp):
        raise ValueError(
            f"spacing: {_spacing_text(sp)} mm is outside {lo:g} .. {hi:g} mm per voxel; give spacing=dz,dy,dx "
            "in mm (or physical=false for cubic voxels)"
        )
    extent = [n * v for n, v in zip(shape, sp)]
    diagonal = math.hypot(*extent)
    pixel = min(sp)
    side = diagonal / pixel
    if not (math.isfinite(diagonal) and math.isfinite(side)) or side > MAX_DEFAULT_SIDE:
        raise ValueError(
            f"spacing: {_spacing_text(sp)} mm on a {'x'.join(map(str, shape))} volume makes its default view "
            f"{side:.3g} pixels wide (its diagonal at one pixel per smallest spacing; at most {MAX_DEFAULT_SIDE}): "
            "give spacing=dz,dy,dx in mm (or physical=false for cubic voxels)"
        )
    size = fvr.default_size(tuple(shape), pixel, tuple(sp))
    return {"extent": extent, "diagonal": diagonal, "pixel_size": pixel, "default_size": [int(size[0]), int(size[1])]}


def scrub(text: str, folder=None) -> str:
    """``text`` without the server's paths: every path inside ``folder`` (the data directory)
    becomes its last component, ``folder`` itself "the data directory"."""
    if folder is None:
        return text
    root = str(folder).rstrip("/")
    text = re.sub(re.escape(root) + r"/(?:[^\s'\"/]+/)*([^\s'\"/]+)", r"\1", text)
    return text.replace(root, "the data directory")


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def volume_id(content_sha256: str, settings: dict) -> str:
    """The id of an upload: a hash of its bytes and of every setting that shapes the spectrum.

    Parameters
    ----------
    content_sha256 : str
        The hex SHA-256 of the uploaded bytes.
    settings : dict
        Every upload setting that changes the spectrum (JSON-serialisable).

    Returns
    -------
    str
        24 hex digits (:data:`ID_PATTERN`).
    """
    h = hashlib.sha256()
    h.update(content_sha256.encode())
    h.update(json.dumps(settings, sort_keys=True, separators=(",", ":")).encode())
    h.update(f"fvr-numba/{fvr.__version__}".encode())
    return h.hexdigest()[:24]


def display_name(name: str | None) -> str:
    """A file name made safe to show (never used as a path): last component, printable, short.

    Parameters
    ----------
    name : str or None
        What the client called its file.

    Returns
    -------
    str
        At most 97 characters; ``"volume"`` for nothing usable.
    """
    if not name:
        return "volume"
    name = re.split(r"[\\/]", str(name))[-1]
    name = "".join(ch for ch in name if ch.isprintable() and ch not in "\x00<>\"'`")
    name = name.strip() or "volume"
    return name[:96] + ("…" if len(name) > 96 else "")


@dataclass
class Record:
    """One volume as it is persisted: every field is saved in ``<id>.json`` (:meth:`to_dict`)."""

    id: str
    name: str
    shape: list  # the file's (z, y, x)
    dtype: str
    format: str
    spacing: list  # (dz, dy, dx) used for rendering (the file's, an override, or 1, 1, 1)
    quality: str
    shading: bool
    status: str = "preparing"  # preparing | ready | failed
    progress: float = 0.1
    stage: str = "queued"  # queued -> transform -> saving -> ready | failed
    error: str | None = None
    nbytes: int = 0
    created: float = field(default_factory=time.time)
    source: str = "upload"
    prepare_seconds: float | None = None  # to the first (plain) view
    reoriented: str = ""  # what the reader did to put the file's axes onto LPS (io._canonical)
    frame: str | None = None  # "LPS" when the reader established the patient frame (meta["frame"])
    units: str | None = None  # "hu": CT numbers, prepared as max(HU + 1000, 0) for DRRs (fvr_numba.drr)
    bone: list | None = None  # [threshold_hu, scale]: the bone map of units "hu"
    # the spectra that are ready: "plain" (views without lights) and "shading" (with the gradient);
    # empty in records from before the parts (then taken from the file)
    parts: dict = field(default_factory=dict)
    shading_progress: float | None = None  # 0..1 while the gradient part is prepared, then 1.0
    shading_error: str | None = None  # why the gradient part is missing (the plain views still render)
    shading_seconds: float | None = None
    estimate: dict | None = None  # the model's prediction (memory.Need.public)
    # what prepare chose for this volume (from the spectrum's info): "storage" (float16 / float32
    # and the predicted float16 error), "filter_choice" (the filter, its predicted aliasing
    # error, the bound, "upgraded" where the preset's own filter would break it), "filter" and
    # "marks" (computed, and the bound on their number)
    prepared: dict | None = None
    # the channels of a channel volume (fvr_numba.channels): "kind" (materials | labels | basis),
    # "names", and the kind's settings ("label_mode", "basis"; a basis volume's value "histogram",
    # served by GET /api/volumes/{id}/histogram, not listed); None for a plain volume
    channels: dict | None = None

    def need_kwargs(self, *, split: bool) -> dict:
        """The :func:`~fvr_numba.service.memory.volume_need` keywords of this record."""
        n = len(self.channels["names"]) if self.channels else 1
        return dict(quality=self.quality, shading=self.shading, split=split, channels=n)

    def prepare_kwargs(self, folder) -> dict:
        """The channel keywords of ``prepare`` for this record (``folder``: where the upload's
        label map waits, ``labels-<id>.npy``)."""
        c = self.channels
        if not c:
            return {}
        if c["kind"] == "materials":
            return {"materials": "auto"}
        if c["kind"] == "basis":
            return {"basis": c["basis"]}
        return {"labels": labels_path(folder, self.id), "label_mode": c["label_mode"], "label_values": c["values"]}

    def to_dict(self) -> dict:
        """The persisted fields (copies)."""
        return {f.name: deepcopy(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict, vid: str | None = None) -> Record:
        """A record read back from its JSON (unknown keys are ignored: newer servers may add some).

        Parameters
        ----------
        d : dict
            The parsed ``<id>.json``.
        vid : str, optional
            The id its file name says; a record naming another is refused.

        Returns
        -------
        Record

        Raises
        ------
        ValueError, TypeError
            Fields missing, of the wrong type, or naming another id.
        """
        if not isinstance(d, dict):
            raise TypeError("the record is not a JSON object")
        names = {f.name for f in fields(cls)}
        rec = cls(**{k: v for k, v in d.items() if k in names})
        if vid is not None and rec.id != vid:
            raise ValueError(f"record names id {rec.id!r}")
        if not isinstance(rec.parts, dict):
            raise ValueError("parts is not an object")
        if rec.status not in ("preparing", "ready", "failed"):
            raise ValueError(f"unknown status {rec.status!r}")
        rec.geometry()
        json.dumps(rec.public(), allow_nan=False)  # types sane enough to be listed
        return rec

    def geometry(self) -> dict:
        """The volume's derived geometry (:func:`geometry`; ValueError naming ``spacing``)."""
        return geometry(self.shape, self.spacing)

    @property
    def shading_pending(self) -> bool:
        """Ready with the plain spectrum, the gradient part asked for and still to come."""
        return self.status == "ready" and self.shading and not self.parts.get("shading") and self.shading_error is None

    @property
    def incomplete(self) -> bool:
        """Failed, or ready without the gradient part it asked for and none coming: uploading
        the volume again prepares what is missing."""
        return self.status == "failed" or (
            self.status == "ready" and self.shading and not self.parts.get("shading") and self.shading_error is not None
        )

    def public(
        self, *, progress: float | None = None, shading_progress: float | None = None, queue_position=None
    ) -> dict:
        """What a client is shown: the persisted fields, the parts, the default view size and
        what the running server knows.

        Parameters
        ----------
        progress : float, optional
            The preparation's progress while it is in one of :data:`PREPARE_STAGES` (else the
            stored value is shown).
        shading_progress : float, optional
            The gradient part's progress while it is pending (else 0).
        queue_position : int, optional
            1-based place in the preparation queue while waiting.

        Returns
        -------
        dict
            JSON-serialisable.
        """
        d = self.to_dict()
        if d["channels"] and "histogram" in d["channels"]:  # a basis volume's: its own route (a few kB)
            d["channels"].pop("histogram")
        if progress is not None and self.status == "preparing" and self.stage in PREPARE_STAGES:
            d["progress"] = progress
        if not d["parts"]:
            d["parts"] = {"plain": self.status == "ready", "shading": self.status == "ready" and self.shading}
        if self.shading_pending:
            d["shading_progress"] = 0.0 if shading_progress is None else shading_progress
        waiting = (self.status == "preparing" and self.stage == "queued") or self.shading_pending
        d["queue_position"] = queue_position if waiting else None
        try:
            d["default_size"] = self.geometry()["default_size"]
        except (TypeError, ValueError):  # refused at upload and at start: never listed
            d["default_size"] = None
        return _finite(d)


def labels_path(folder, vid: str):
    """Where an upload's label map waits for its preparation (removed after it)."""
    from pathlib import Path

    return Path(folder) / f"labels-{vid}.npy"
