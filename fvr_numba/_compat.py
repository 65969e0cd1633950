"""The public API's conventions in one place: deprecated spellings and the progress callback.

* **Deprecate, don't break.**  An old keyword keeps working for one release with a
  ``DeprecationWarning`` that names the new spelling (:func:`renamed`); the docs show only the
  new one.
* **One progress convention**: ``progress(done, total, stage)`` -- two numbers (``done`` of
  ``total``: views, frames, or a fraction of 1.0 for a preparation) and a short stage name
  (``"views"``, ``"transform"``, ...).  :func:`progress_caller` wraps what a user passes: a
  callable of three arguments is called as it is; one of two (the old ``(fraction, stage)`` of
  ``prepare`` or ``(done, total)`` of ``render_many``) still works, with a warning.
"""

from __future__ import annotations

import inspect
import warnings

_MISSING = object()


def warn_deprecated(message: str, stacklevel: int = 3) -> None:
    """A ``DeprecationWarning`` with ``message``, attributed to the caller's caller."""
    warnings.warn(message, DeprecationWarning, stacklevel=stacklevel)


def renamed(func: str, old: str, new: str, old_value, new_value, default=None, stacklevel: int = 4):
    """The value of a keyword renamed from ``old`` to ``new`` in ``func``.

    ``old_value`` is what the caller gave for the old name (``_MISSING`` when nothing), and
    ``new_value`` for the new one (``default`` when nothing).  Giving both is a ``TypeError``;
    the old one alone warns and is used.
    """
    if old_value is _MISSING:
        return new_value
    if new_value is not default and new_value is not _MISSING:
        raise TypeError(f"{func}: give {new}= only ({old}= is its deprecated spelling)")
    warn_deprecated(f"{func}({old}=...) is deprecated: use {new}=", stacklevel=stacklevel)
    return old_value


def _positional_arity(fn) -> int | None:
    """How many positional arguments ``fn`` takes (None: any number, or unknown)."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return None
    n = 0
    for p in sig.parameters.values():
        if p.kind is p.VAR_POSITIONAL:
            return None
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
            n += 1
    return n


def progress_caller(progress, func: str, old: str):
    """``progress`` as a callable ``(done, total, stage)`` (or None).

    Parameters
    ----------
    progress : callable or None
        What the user passed.
    func : str
        The public function's name, for messages.
    old : {"fraction_stage", "done_total"}
        How a two-argument callable was called before this convention: ``prepare``'s
        ``(fraction, stage)`` or ``render_many``'s ``(done, total)``.

    Returns
    -------
    callable(done, total, stage) or None

    Raises
    ------
    TypeError
        ``progress`` is neither None nor callable.
    """
    if progress is None:
        return None
    if not callable(progress):
        raise TypeError(f"{func}: progress must be callable(done, total, stage) or None, got {progress!r}")
    if _positional_arity(progress) != 2:
        return progress
    warn_deprecated(
        f"{func}: a progress callable of two arguments is deprecated; it is called as progress(done, total, stage)",
        stacklevel=4,
    )
    if old == "fraction_stage":
        return lambda done, total, stage: progress(done / total if total else 1.0, stage)
    return lambda done, total, stage: progress(done, total)
