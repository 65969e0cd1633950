"""The sizes of one preparation: padded grid, slabs, bands, stores, bytes per pass, and the room
checks made before anything is allocated (:mod:`fvr_numba.preparation` uses them; no work here).
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from . import layout, spectrum
from .filters import Filter


def smooth_len(n: int, *, multiple: int = 1, odd: bool = False) -> int:
    """Smallest m >= n with only prime factors 2, 3, 5, 7 (odd: 3, 5, 7), divisible by
    ``multiple``: a fast FFT length for pocketfft."""
    m = max(1, int(n))
    while True:
        if m % multiple == 0 and (not odd or m % 2 == 1):
            r = m
            for p in (2, 3, 5, 7):
                while r % p == 0:
                    r //= p
            if r == 1:
                return m
        m += 1


def _padded_len(n: int, sigma: float) -> int:
    return smooth_len(int(math.ceil(sigma * n)), multiple=2)


def padded_grid(shape, sigma: float) -> tuple:
    """The padded grid (Nz, Ny, Nx) of a volume of ``shape`` with zero padding ``sigma``."""
    return tuple(_padded_len(int(n), sigma) for n in shape)


_ENV = {
    "slab_bytes": "FVR_PREP_SLAB_BYTES",
    "ram_temp_bytes": "FVR_PREP_RAM_TEMP_BYTES",
    "t1_ram_bytes": "FVR_PREP_T1_RAM_BYTES",
}


@dataclass(frozen=True)
class Budgets:
    """Memory budgets of one ``prepare`` / ``estimate`` call (bytes).

    Attributes
    ----------
    slab_bytes : int
        Working-set target of one pass's slab / band buffers (default 768 MiB).  A grid whose
        padded volume and half transform fit it is transformed whole.  Environment variable
        (read by ``fvr`` only, through :meth:`from_env`): ``FVR_PREP_SLAB_BYTES``.
    ram_temp_bytes : int
        Intermediates (and the in-RAM spectrum) up to this size stay in RAM, beyond it they go
        to unlinked temporary files (default 2 GiB; ``FVR_PREP_RAM_TEMP_BYTES``).
    t1_ram_bytes : int
        ... and the x-rfft intermediate (T1) up to this size, beside the in-RAM spectrum, when
        the Hartley intermediate (T2) is on disk anyway (default 6 GiB;
        ``FVR_PREP_T1_RAM_BYTES``).
    """

    slab_bytes: int = 768 << 20
    ram_temp_bytes: int = 2 << 30
    t1_ram_bytes: int = 6 << 30

    def __post_init__(self):
        for k in _ENV:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"budgets: {k} must be an integer number of bytes, got {v!r}")
            if v < 1:
                raise ValueError(f"budgets: {k} must be >= 1 byte, got {v}")

    @classmethod
    def from_env(cls, environ) -> Budgets:
        """The budgets named in ``environ`` (``FVR_PREP_SLAB_BYTES``, ``FVR_PREP_RAM_TEMP_BYTES``,
        ``FVR_PREP_T1_RAM_BYTES``; the defaults for the others).

        Parameters
        ----------
        environ : mapping
            ``os.environ`` where configuration enters (the CLI), or any mapping of strings.

        Returns
        -------
        Budgets

        Raises
        ------
        ValueError
            A variable is not a positive integer.
        """
        kw = {}
        for k, var in _ENV.items():
            raw = environ.get(var)
            if raw is None or str(raw).strip() == "":
                continue
            try:
                kw[k] = int(str(raw).strip())
            except ValueError:
                raise ValueError(f"{var} must be an integer number of bytes, got {raw!r}") from None
        return cls(**kw)


#: Pass 1's slab buffers when the grid is transformed whole (bytes).
_WHOLE_SLAB_BYTES = 16 << 20


class _Plan:
    """Sizes of one preparation: slabs, bands, stores, bytes per stage."""

    def __init__(
        self,
        shape,
        flt: Filter,
        shading,
        storage,
        adaptive,
        budgets: Budgets,
        to_file: bool,
        itemsize=2,
        slab=None,
        extra: int = 0,
    ):
        self.shape = tuple(int(n) for n in shape)
        self.flt = flt
        self.padded = padded_grid(self.shape, flt.sigma)
        nz, ny, nx = self.shape
        Nz, Ny, Nx = self.padded
        Nh = Nx // 2 + 1
        self.Nh = Nh
        self.radius = flt.width // 2
        self.halo = layout.halo_for(flt.width)
        self.stride = Nx + self.halo
        self.shading = bool(shading)
        self.extra = int(extra)  # channel spectra besides the data's (fvr_numba.channels)
        self.nspec = (2 if shading else 1) + self.extra
        self.adaptive = adaptive
        self.storage = storage
        self.budgets = budgets
        self.to_file = bool(to_file)
        self.itemsize = itemsize
        b = max(1, int(budgets.slab_bytes if slab is None else slab))
        self.slab_bytes = b
        # pass 1: per input plane: source + float32 x + |grad f| (+ per channel spectrum its
        # values, normalised copy and D's share) + the x-padded plane + its rfft (and the band
        # copies) per spectrum
        p1 = ny * nx * (itemsize + 8 + 12 * self.extra) + self.nspec * ny * (Nx * 4 + Nh * 8 * 2)
        self.sz1 = max(1, min(nz, b // p1))
        # pass 2: per x-frequency column: the T1 column, z- and y-padded copies, the FFT, H and e
        p2 = nz * ny * 8 + Nz * ny * 8 + 2 * Nz * Ny * 8 + Nz * Ny * 4 * 2
        self.bw = max(1, min(Nh, b // p2))
        # passes 3, 4: per output plane: e rows and two rank-filter temporaries per spectrum, H,
        # the encoded rows
        p3 = Ny * Nx * (4 * 3 * (self.nspec if adaptive else 0) + 4 + 1) + Ny * self.stride * 4
        self.sz3 = max(1, min(Nz, b // p3))
        self.bands = [(a, min(Nh, a + self.bw) - a) for a in range(0, Nh, self.bw)]
        vox = Nz * Ny * Nx
        self.t1_bytes = self.nspec * nz * ny * Nh * 8
        self.t2_bytes = self.nspec * vox * 4
        self.temp_bytes = self.t1_bytes + self.t2_bytes
        self.item = 2 if storage == "float16" else 4
        self.spec_len = Nz * Ny * self.stride + layout.LANES
        self.spec_bytes = self.nspec * self.spec_len * self.item
        self._place_stores(vox, b)
        if self.whole:
            self.bw = Nh
            self.bands = [(0, Nh)]
            # pass 1 then only reads slabs into reused buffers: small ones stay in cache
            self.sz1 = max(1, min(nz, _WHOLE_SLAB_BYTES // (ny * nx * (itemsize + 8))))
        self._peaks(itemsize)

    def _place_stores(self, vox: int, b: int) -> None:
        # T2 (H, read twice in each later pass) stays in RAM where it fits ram_temp_bytes beside
        # the in-RAM spectrum; T1 (written once, read once) too, else up to t1_ram_bytes when T2
        # is on disk anyway
        # (decided as if the spectrum were in RAM, so that a file only ever saves its bytes)
        ram_temp, t1_ram = self.budgets.ram_temp_bytes, self.budgets.t1_ram_bytes
        self.t2_on_disk = self.t2_bytes + self.spec_bytes > ram_temp
        ram = self.spec_bytes + (0 if self.t2_on_disk else self.t2_bytes)
        self.t1_on_disk = self.t1_bytes + ram > (t1_ram if self.t2_on_disk else ram_temp)
        self.temp_on_disk = self.t1_on_disk or self.t2_on_disk
        # a grid whose padded volume (per spectrum) and half transform fit the slab budget is
        # transformed whole: embedded in place, one rfftn, H written over the padded volume (no
        # T1, no band copies, one buffer fewer to first-touch)
        Nz, Ny, _ = self.padded
        self.whole = not self.temp_on_disk and self.nspec * vox * 4 + Nz * Ny * self.Nh * 8 <= b

    def _peaks(self, itemsize: int) -> None:
        nz, ny, nx = self.shape
        Nz, Ny, Nx = self.padded
        Nh = self.Nh
        r = self.radius
        # the buffers actually held per pass (the sizing above is a conservative bound), and the
        # peak: the largest of the passes' buffers plus the stores alive during that pass
        a1 = ny * nx * (itemsize + 8 + 12 * self.extra) + self.nspec * ny * (
            Nx * 4 + Nh * 8 * (2 if self.t1_on_disk else 1)
        )
        a2 = Nz * ny * 8 + Nz * Ny * 8 + (Nz * Ny * 8 if self.t2_on_disk else 0)
        a3 = Ny * Nx * (4 * (2 if self.t2_on_disk else 0) + 4 + 1)
        a4 = a3 + (Ny * self.stride * self.item if self.to_file else 0)
        t1 = 0 if self.t1_on_disk else self.t1_bytes
        t2 = 0 if self.t2_on_disk else self.t2_bytes
        spec_ram = 0 if self.to_file else self.spec_bytes
        planes = (self.sz3 + 4 * r) * self.nspec
        n2 = self.bw
        if self.whole:
            # pass 1: x and |grad f| per plane beside the padded volumes (T2's bytes: H is written
            # over them); pass 2: one half transform beside them
            a1, a2, n2 = ny * nx * (itemsize + 8 + 12 * self.extra), Nz * Ny * Nh * 8, 1
            t1 = 0
        self.stage_peaks = {
            "pass1": (self.sz1 + 2) * a1 + (t2 if self.whole else t1),
            "pass2": n2 * a2 + t1 + t2,
            "pass3": planes * a3 + t2,
            "pass4": planes * a4 + t2 + spec_ram,
        }
        self.work_bytes = max((self.sz1 + 2) * a1, n2 * a2, planes * a4)
        # + 15 % and 64 MiB for what the model leaves out (FFT scratch, numpy temporaries, heap
        # fragmentation): bench.big measured 7-16 % above the bare sum at 256^3 and 600x512x512
        self.peak_bytes = int(1.15 * max(self.stage_peaks.values())) + (64 << 20)

    def replace(self, *, flt: Filter | None = None, storage: str | None = None) -> _Plan:
        """The same preparation with another filter or storage."""
        return _Plan(
            self.shape,
            self.flt if flt is None else flt,
            self.shading,
            self.storage if storage is None else storage,
            self.adaptive,
            self.budgets,
            self.to_file,
            self.itemsize,
            self.slab_bytes,
            self.extra,
        )


# time model (fitted to python -m bench.big on this project's 2-core machine, bench/RESULTS.md:
# 20 ns per padded voxel at 600 x 512 x 512 with the intermediates in RAM or in the page cache
# (256^3: 15 ns); 1024^3's 18 GB of temp and spectrum writes run at disk speed beyond the first
# few GB; without adaptive filtering pass 3 (~18 % of the work) is not run)
_SEC_PER_VOXEL = 20e-9
_NO_MARKS_FACTOR = 0.8
_CACHE_ABSORBS = 3e9
_WRITE_CACHED = 1.5e9
_WRITE_DISK = 0.18e9


def cost(plan: _Plan, adaptive: bool) -> dict:
    """The numbers :func:`fvr_numba.preparation.estimate` reports for ``plan``."""
    nvox = int(math.prod(plan.shape))
    Nvox = int(math.prod(plan.padded))
    file_bytes = spectrum.HEADER_RESERVE + plan.nspec * (-(-plan.spec_len * plan.item // 4096) * 4096)
    # seconds: per padded voxel and spectrum (memory-bound passes and FFTs, page-cache I/O
    # included), plus what the temp and spectrum files write beyond what the page cache absorbs
    written = (
        (plan.t1_bytes if plan.t1_on_disk else 0)
        + (plan.t2_bytes if plan.t2_on_disk else 0)
        + (plan.spec_bytes if plan.to_file else 0)
    )
    fast = min(written, _CACHE_ABSORBS)
    seconds = (
        plan.nspec * Nvox * _SEC_PER_VOXEL * (1.0 if adaptive else _NO_MARKS_FACTOR)
        + fast / _WRITE_CACHED
        + (written - fast) / _WRITE_DISK
    )
    return {
        "shape": list(plan.shape),
        "padded": list(plan.padded),
        "voxels": nvox,
        "peak_bytes": int(plan.peak_bytes),
        "prepare_bytes_per_voxel": plan.peak_bytes / nvox,
        "spectrum_bytes": int(plan.spec_bytes),
        "spectrum_bytes_per_voxel": plan.spec_bytes / nvox,
        "file_bytes": int(file_bytes),
        "temp_bytes": int(plan.temp_bytes),
        "temp_on_disk": bool(plan.temp_on_disk),
        "seconds": float(seconds),
        "stages": {
            **{f"peak_{k}": int(v) for k, v in plan.stage_peaks.items()},
            "slab_buffers": int(plan.work_bytes),
            "t1_x_rfft": int(plan.t1_bytes),
            "t2_hartley_and_energy": int(plan.t2_bytes),
            "spectrum_in_ram": 0 if plan.to_file else int(plan.spec_bytes),
        },
    }


def _available_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def default_tmp() -> str:
    return tempfile.gettempdir()


def check_room(plan: _Plan, out_path) -> None:
    """MemoryError / OSError before allocating when the run cannot fit."""
    avail = _available_bytes()
    if avail is not None and plan.peak_bytes > avail:
        hint = "" if out_path is not None else "; pass path=FILE to write the spectrum to a file instead"
        raise MemoryError(
            f"preparing a {plan.shape} volume needs about {plan.peak_bytes / 2**30:.1f} GiB of memory, "
            f"{avail / 2**30:.1f} GiB available{hint}"
        )
    if plan.temp_on_disk or out_path is not None:
        d = out_path.parent if out_path is not None else Path(default_tmp())
        need = (plan.temp_bytes if plan.temp_on_disk else 0) + (plan.spec_bytes if out_path is not None else 0)
        free = shutil.disk_usage(d).free
        if need > free:
            raise MemoryError(
                f"preparing a {plan.shape} volume needs about {need / 2**30:.1f} GiB of disk in the "
                f"{'spectrum file' if out_path is not None else 'temporary'} folder, {free / 2**30:.1f} GiB free"
            )
