"""Crash recovery at start: what :meth:`Store.load_persisted` makes of the data directory.

* a record (``<id>.json``, status ``preparing``) is written when an upload is accepted, and
  rewritten as ``ready`` only after its spectrum file has been written (temporary name, fsync,
  rename) and read back with every checksum verified;
* on start, leftover temporary files are deleted (``tmp/`` entirely: uploads, parked volumes,
  spectra being written), a volume whose preparation was interrupted is reported as ``failed``
  (or ``ready`` when its spectrum file had been completed and verifies; a plain spectrum whose
  gradient part was interrupted stays ``ready`` with ``shading_error`` saying so, and uploading
  the volume again prepares that part), and every stored spectrum's header and size is checked,
  so a truncated or foreign file is reported instead of served (bit flips inside the arrays are
  caught by the checksums when the spectrum is first mapped).
"""

from __future__ import annotations

import json
import logging
import struct

import fvr_numba as fvr

from .files import SET_ASIDE, TMP_RE, set_aside
from .records import ID_RE, Record
from .spectra import Condemned, check_identity, classify

log = logging.getLogger("fvr.service")

INTERRUPTED = "preparation was interrupted (the server stopped); upload the volume again"
INTERRUPTED_SHADING = (
    "the shading spectrum's preparation was interrupted (the server stopped); upload the "
    "volume again to add it (views without lights render)"
)


def set_parts(rec: Record, shaded: bool) -> None:
    """The parts of a ready record from its file: a plain file of a record with shading is
    its first part, whose gradient part this server will not finish (it was stopped)."""
    rec.parts = {"plain": True, "shading": bool(shaded)}
    if rec.shading and not shaded and rec.shading_error is None:
        rec.shading_error, rec.shading_progress = INTERRUPTED_SHADING, None
    elif shaded:
        rec.shading_error, rec.shading_progress = None, 1.0


def check_spectrum_file(store, rec: Record, verify: bool) -> tuple[Exception | None, bool]:
    """(None, has the gradient) when ``<id>.fvr`` is a complete spectrum of ``rec``, else (the
    problem, False): :class:`~.spectra.Condemned` (missing, or its content is wrong) or
    :class:`~.exceptions.Unavailable` (a resource fault: nothing is known of the file)."""
    path = store.spectra.path(rec.id)
    if not path.exists():
        return Condemned("the spectrum file is missing", missing=True), False
    try:
        spec = fvr.Spectrum.load(path, mmap=True, verify=verify)
        check_identity(spec, rec)
    except (OSError, MemoryError, ValueError, KeyError, TypeError, struct.error) as exc:
        return classify(exc, rec.id), False
    return None, spec.shading


def _spectrum_nbytes(store, vid: str) -> int:
    try:
        return int(fvr.Spectrum.load(store.spectra.path(vid), mmap=True, verify=False).nbytes)
    except (fvr.SpectrumFileError, OSError, ValueError):
        return 0


def _clean(store, report: dict) -> set[str]:
    """Delete temporary files and spectra without a record; the ids that have a record."""
    for f in list(store.tmp_dir.glob("*")) + [f for f in store.dir.iterdir() if TMP_RE.match(f.name)]:
        try:
            f.unlink()
            report["removed_tmp"] += 1
        except OSError:
            pass
    metas = {m.stem for m in store.dir.glob("*.json") if ID_RE.match(m.stem)}
    for f in store.dir.glob("*.fvr"):
        if ID_RE.match(f.stem) and f.stem not in metas:
            try:
                f.unlink()
                report["removed_orphans"] += 1
            except OSError:
                pass
    return metas


def _reconcile(store, rec: Record, report: dict) -> None:
    """Bring a loaded record in line with its spectrum file (a file whose content is wrong is
    quarantined, never deleted; one that cannot be opened for want of a resource is left alone)."""
    if rec.status not in ("ready", "failed"):
        # interrupted: ready after all if its spectrum file was completed and verifies
        problem, shaded = check_spectrum_file(store, rec, verify=True)
        if problem is None:
            rec.nbytes = rec.nbytes or _spectrum_nbytes(store, rec.id)
            set_parts(rec, shaded)
            rec.status, rec.stage, rec.progress, rec.error = "ready", "ready", 1.0, None
            store.persist(rec)
            report["recovered"] += 1
        else:
            condemned = isinstance(problem, Condemned) and not problem.missing
            store.mark_failed(rec, INTERRUPTED, quarantine=condemned)
    elif rec.status == "ready":
        problem, shaded = check_spectrum_file(store, rec, verify=False)
        if isinstance(problem, Condemned):
            msg = f"the stored spectrum is unreadable ({problem.reason}); upload the volume again"
            store.mark_failed(rec, msg, quarantine=not problem.missing)
        elif problem is not None:  # a resource fault: left as it is, mapped (and checked) on first view
            log.warning("could not check the spectrum of %s at start: %s", rec.id, problem)
        elif rec.parts != {"plain": True, "shading": shaded} or (
            rec.shading and not shaded and rec.shading_error is None
        ):
            set_parts(rec, shaded)
            store.persist(rec)


def _reason(exc: BaseException) -> str:
    """Why a record could not be loaded, without a server path."""
    if isinstance(exc, OSError):
        return f"cannot read it ({exc.strerror or type(exc).__name__})"
    return f"{type(exc).__name__}: {exc}"[:300]


def _set_aside(store, vid: str, exc: BaseException, report: dict) -> None:
    """A record that cannot be loaded (or listed) is renamed out of the way with its spectrum,
    so that the server starts and lists the others; the error goes to the report."""
    entry = {"id": vid, "error": _reason(exc), "renamed": []}
    for name in (f"{vid}.json", f"{vid}.fvr"):
        path = store.dir / name
        if not path.exists():
            continue
        try:
            entry["renamed"].append(set_aside(path, SET_ASIDE).name)
        except OSError as err:
            entry["error"] += f"; it could not be renamed ({err.strerror or err}), so it is skipped"
    log.warning("record %s.json set aside: %s (now %s)", vid, entry["error"], ", ".join(entry["renamed"]) or "-")
    report["set_aside"].append(entry)


def load_persisted(store) -> int:
    """Register the volumes found in ``store``'s data directory; returns how many are ready.

    Ready volumes are served again (spectra are mapped lazily, checksums verified then);
    an interrupted preparation, a missing or structurally broken spectrum file becomes a
    ``failed`` record with the reason; leftover temporary files and spectrum files without
    a record are deleted; a record that cannot be loaded or listed (not JSON, wrong types, a
    geometry that overflows) is set aside with its spectrum (``<id>.json.bad-<time>``) and
    named with its error in ``report["set_aside"]``.  What was done is in
    ``store.startup_report``."""
    report = {"ready": 0, "failed": 0, "recovered": 0, "removed_tmp": 0, "removed_orphans": 0, "set_aside": []}
    metas = _clean(store, report)
    for vid in sorted(metas):
        meta = store.dir / f"{vid}.json"
        try:
            rec = Record.from_dict(json.loads(meta.read_text()), vid)
        except (OSError, ValueError, TypeError, AttributeError, KeyError, OverflowError, RecursionError) as exc:
            _set_aside(store, vid, exc, report)
            continue
        store.register(rec)
        _reconcile(store, rec, report)
        report["ready" if rec.status == "ready" else "failed"] += 1
    store.startup_report = report
    if report["failed"] or report["removed_tmp"] or report["set_aside"] or report["removed_orphans"]:
        log.warning(
            "data directory %s: %s", store.dir, {k: v if k != "set_aside" else len(v) for k, v in report.items()}
        )
    return report["ready"]
