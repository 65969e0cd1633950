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


def _env_float(name: str, default: float) -> float:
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


def _default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "fvr-numba"


@dataclass
class Settings:
    """Service limits; :meth:`from_env` reads the ``FVR_*`` environment variables."""

    data_dir: Path = field(default_factory=_default_data_dir)
    max_upload_mb: float = 512.0
    max_voxels: int = 1 << 26  # 67 M voxels, e.g. 512 x 512 x 256
    cache_mb: float = 2048.0  # prepared spectra kept in memory
    frame_cache_mb: float = 64.0  # encoded images (ETag cache)
    token: str | None = None
    demo: bool = True
    max_pending: int = 8  # uploads waiting for (or in) preparation; more is a 503
    render_threads: int = max(2, os.cpu_count() or 2)
    turntable_seconds: float = 60.0  # time limit of one turntable (FVR_TURNTABLE_SECONDS)

    @classmethod
    def from_env(cls, **overrides) -> "Settings":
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
        s = cls(
            data_dir=Path(os.environ["FVR_DATA_DIR"]) if os.environ.get("FVR_DATA_DIR") else _default_data_dir(),
            max_upload_mb=_env_float("FVR_MAX_UPLOAD_MB", cls.max_upload_mb),
            max_voxels=int(_env_float("FVR_MAX_VOXELS", cls.max_voxels)),
            cache_mb=_env_float("FVR_CACHE_MB", cls.cache_mb),
            frame_cache_mb=_env_float("FVR_FRAME_CACHE_MB", cls.frame_cache_mb),
            token=os.environ.get("FVR_TOKEN") or None,
            demo=os.environ.get("FVR_DEMO", "1").strip().lower() not in ("0", "false", "no", "off"),
            max_pending=int(_env_float("FVR_MAX_PENDING", cls.max_pending)),
            turntable_seconds=_env_float("FVR_TURNTABLE_SECONDS", cls.turntable_seconds),
        )
        for k, v in overrides.items():
            if v is not None:
                setattr(s, k, Path(v) if k == "data_dir" else v)
        return s

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * (1 << 20))
