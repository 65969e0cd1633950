"""The service's settings: limits, the data directory, the token and the demo.

``create_app(settings)`` takes a :class:`Settings`; ``fvr serve`` builds one from the ``FVR_*``
environment variables and its own options, and ``create_app()`` without one (as
``uvicorn --factory fvr_numba.service.app:create_app`` calls it) reads the environment.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path


def _env_float(name: str, default: float | None) -> float | None:
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return default
    try:
        v = float(raw)
    except ValueError:
        raise ValueError(f"environment variable {name} must be a number, got {raw!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"environment variable {name} must be positive, got {raw!r}")
    return v


def _env_int(name: str, default: int | None) -> int | None:
    v = _env_float(name, None)
    if v is None:
        return default
    if v != int(v):
        raise ValueError(f"environment variable {name} must be a whole number, got {os.environ[name]!r}")
    return int(v)


#: The environment variables :meth:`Settings.from_env` reads, and what each sets (for
#: ``fvr serve --help``).
ENVIRONMENT = {
    "FVR_DATA_DIR": "where records and spectra are kept (default ~/.local/share/fvr-numba)",
    "FVR_MEMORY_MB": "the memory budget of uploads, preparations and renders in flight (default 75 % of the machine's)",
    "FVR_RENDER_MB": "the most one view or turntable may hold, predicted before it starts (default a quarter of "
    "the budget, at most 1 GiB)",
    "FVR_MAX_VOXELS": "the largest volume, in voxels (default derived from the budget)",
    "FVR_MAX_UPLOAD_MB": "the largest upload (default 2 GiB, or 2 bytes per voxel of the voxel limit)",
    "FVR_CACHE_MB": "bytes of spectra kept mapped (default 2048)",
    "FVR_CACHE_COUNT": "spectra kept mapped at most (default 1024; from the descriptor limit where a map holds one)",
    "FVR_FRAME_CACHE_MB": "bytes of encoded views kept for ETags (default 64)",
    "FVR_TOKEN": "bearer token required to upload and delete (default none)",
    "FVR_DEMO": "0 to start without the demo volume",
    "FVR_MAX_PENDING": "uploads waiting for preparation at most, more are a 503 (default 8)",
    "FVR_TURNTABLE_SECONDS": "time limit of one turntable (default 60)",
    "FVR_KEEP_ALIVE_SECONDS": "an idle keep-alive connection is closed after this (default 5)",
    "FVR_HEADER_SECONDS": "a request's line and headers must arrive within this (default 10)",
    "FVR_READ_SECONDS": "a request body that sends nothing for this long is dropped, and so is a client that "
    "reads nothing of its answer for this long (default 30)",
    "FVR_LIMIT_CONCURRENCY": "connections at once; more are answered 503 and closed (default from the "
    "descriptor limit: (RLIMIT_NOFILE - 64) / 2, 32 .. 4096)",
    "FVR_MAX_HEADER_BYTES": "largest request line and headers (default 16384)",
    "FVR_SHUTDOWN_SECONDS": "on SIGTERM, requests in flight get this long before they are cancelled (default 3)",
}


def _default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "fvr-numba"


@dataclass
class Settings:
    """Service limits; :meth:`from_env` reads the ``FVR_*`` environment variables.

    ``memory_mb``, ``max_voxels`` and ``max_upload_mb`` left None are derived when the settings
    are made (:mod:`fvr_numba.service.memory`): the budget from the machine's memory, the voxel
    limit from the model of ``prepare`` and the budget, the upload limit from the voxel limit.
    ``derived`` names the ones that were.  ``cache_count`` and ``limit_concurrency`` left None
    are derived by the store and the server (from the process's descriptor limit).

    The connection bounds (``keep_alive_seconds``, ``header_seconds``, ``read_seconds``,
    ``limit_concurrency``, ``max_header_bytes``, ``shutdown_seconds``) apply to ``fvr serve``
    (:mod:`fvr_numba.service.serving`); ``uvicorn --factory`` uses uvicorn's own options.
    """

    data_dir: Path = field(default_factory=_default_data_dir)
    max_upload_mb: float | None = None  # None: derived (>= 2 GiB, memory.derived_max_upload_mb)
    max_voxels: int | None = None  # None: derived from the budget (memory.derived_max_voxels)
    memory_mb: float | None = None  # None: 75 % of the machine's memory (memory.default_memory_mb)
    cache_mb: float = 2048.0  # prepared spectra kept mapped
    cache_count: int | None = None  # ... and how many at most (None: store.mapping.default_cache_count)
    frame_cache_mb: float = 64.0  # encoded images (ETag cache)
    token: str | None = None
    demo: bool = True
    max_pending: int = 8  # uploads waiting for (or in) preparation; more is a 503
    render_threads: int = max(2, os.cpu_count() or 2)
    turntable_seconds: float = 60.0  # time limit of one turntable (FVR_TURNTABLE_SECONDS)
    memory_wait_seconds: float = 600.0  # how long an upload's read may wait for room in the budget
    render_mb: float | None = (
        None  # the most one view or turntable may hold (FVR_RENDER_MB); None: render_jobs' default
    )
    render_wait_seconds: float = 5.0  # how long a render waits for room in the budget before its 503
    # connections (fvr serve): an idle keep-alive connection is closed after keep_alive_seconds;
    # a request's head must arrive within header_seconds of the connection (or of its first
    # byte); a body that sends nothing for read_seconds is dropped; at most limit_concurrency
    # connections at once (None: from the descriptor limit), more are answered 503 and closed;
    # a head (request line and headers) of at most max_header_bytes; SIGTERM stops within
    # shutdown_seconds (requests in flight cancelled) plus a second and a half at most
    keep_alive_seconds: float = 5.0
    header_seconds: float = 10.0
    read_seconds: float = 30.0
    limit_concurrency: int | None = None
    max_header_bytes: int = 16384
    shutdown_seconds: float = 3.0
    derived: tuple = ()

    def __post_init__(self):
        from . import memory

        derived = []
        if self.memory_mb is None:
            self.memory_mb = memory.default_memory_mb()
            derived.append("memory_mb")
        if self.max_voxels is None:
            self.max_voxels = memory.derived_max_voxels(self.memory_bytes)
            derived.append("max_voxels")
        self.max_voxels = int(self.max_voxels)
        if self.max_upload_mb is None:
            self.max_upload_mb = memory.derived_max_upload_mb(self.max_voxels)
            derived.append("max_upload_mb")
        self.derived = tuple(derived)

    @classmethod
    def from_env(cls, **overrides) -> Settings:
        """Settings from the ``FVR_*`` environment variables.

        Parameters
        ----------
        **overrides
            Field values that take precedence over the environment (None: keep the
            environment's), e.g. ``data_dir`` and ``demo`` from ``fvr serve``'s options.

        Returns
        -------
        Settings
            ValueError names a variable that is not a positive number.
        """
        voxels = _env_float("FVR_MAX_VOXELS", None)
        kw = dict(
            data_dir=Path(os.environ["FVR_DATA_DIR"]) if os.environ.get("FVR_DATA_DIR") else _default_data_dir(),
            max_upload_mb=_env_float("FVR_MAX_UPLOAD_MB", None),
            max_voxels=None if voxels is None else int(voxels),
            memory_mb=_env_float("FVR_MEMORY_MB", None),
            cache_mb=_env_float("FVR_CACHE_MB", cls.cache_mb),
            frame_cache_mb=_env_float("FVR_FRAME_CACHE_MB", cls.frame_cache_mb),
            token=os.environ.get("FVR_TOKEN") or None,
            demo=os.environ.get("FVR_DEMO", "1").strip().lower() not in ("0", "false", "no", "off"),
            max_pending=int(_env_float("FVR_MAX_PENDING", cls.max_pending)),
            turntable_seconds=_env_float("FVR_TURNTABLE_SECONDS", cls.turntable_seconds),
            render_mb=_env_float("FVR_RENDER_MB", None),
            cache_count=_env_int("FVR_CACHE_COUNT", None),
            keep_alive_seconds=_env_float("FVR_KEEP_ALIVE_SECONDS", cls.keep_alive_seconds),
            header_seconds=_env_float("FVR_HEADER_SECONDS", cls.header_seconds),
            read_seconds=_env_float("FVR_READ_SECONDS", cls.read_seconds),
            limit_concurrency=_env_int("FVR_LIMIT_CONCURRENCY", None),
            max_header_bytes=_env_int("FVR_MAX_HEADER_BYTES", cls.max_header_bytes),
            shutdown_seconds=_env_float("FVR_SHUTDOWN_SECONDS", cls.shutdown_seconds),
        )
        for k, v in overrides.items():
            if v is not None:
                kw[k] = Path(v) if k == "data_dir" else v
        return cls(**kw)

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * (1 << 20))

    @property
    def memory_bytes(self) -> int:
        return int(self.memory_mb * (1 << 20))

    def source(self, name: str) -> str:
        """Where a limit came from, for messages: ``FVR_MAX_VOXELS`` or how it was derived."""
        from .memory import gb

        env = {"max_voxels": "FVR_MAX_VOXELS", "max_upload_mb": "FVR_MAX_UPLOAD_MB", "memory_mb": "FVR_MEMORY_MB"}[name]
        if name not in self.derived:
            return env
        return {
            "memory_mb": "75 % of this machine's memory; FVR_MEMORY_MB sets it",
            "max_voxels": f"derived from the memory budget of {gb(self.memory_bytes)} by the preparation's "
            "model; FVR_MAX_VOXELS sets it",
            "max_upload_mb": "the default; FVR_MAX_UPLOAD_MB sets it",
        }[name]
