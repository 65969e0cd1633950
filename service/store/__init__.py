"""The volume store: records, background preparation within the memory budget, a bounded LRU
of spectra, and their persistence in ``FVR_DATA_DIR`` (``<id>.fvr`` spectrum + ``<id>.json``
record).  Only content hashes are ever used as file names.

One module per job:

* :mod:`.records` -- :class:`Record` (exactly the persisted fields), ids and display names;
* :mod:`.jobs` -- the preparation queue, each volume's runtime :class:`~.jobs.Progress` and the
  progress rate (per store);
* :mod:`.work` -- the worker: a job's memory, each part of a preparation, failures;
* :mod:`.spectra` -- the LRU of mapped spectra (bounded by bytes and count), their loading
  (a resource fault is a 503, only a content failure condemns a file, which is quarantined)
  and the swap of a new file;
* :mod:`.mapping` -- spectra mapped without holding a file descriptor;
* :mod:`.recovery` -- what the start-up makes of the data directory after a crash (a record
  that cannot be loaded is set aside with its error, and the server starts);
* :mod:`.admission` -- the limits checked before an upload is read, and its read reserved;
* :mod:`.submission` -- a submission (:meth:`Store.submit`): the record registered or reused,
  its need checked, the volume parked in ``tmp/`` and the job queued;
* :mod:`.files` -- the data directory's lock, atomic writes, temporary, quarantined and
  set-aside names;
* :mod:`.facade` -- :class:`Store`, the one object the routers call
  (``spectrum(vid, lit=)``, ``frames``, ``memory``, ``settings``, ``require/get/list/delete/
  admit/submit``).

Preparation:

* an upload is admitted against the memory budget before it is read (:meth:`Store.admit`: its
  header's voxels against the voxel limit, 413; the model's need against the budget and the
  disk, 507) and while it is read its array is reserved in the ledger
  (:class:`~fvr_numba.service.memory.MemoryLedger`);
* :meth:`Store.submit` parks the volume as a ``.npy`` in the data directory's ``tmp/`` (so a
  volume waiting for its turn holds no memory) and queues its preparation; preparations run one
  at a time, each after reserving its predicted peak (it waits while reads hold the rest).
"""

from __future__ import annotations

from ..memory import release_memory
from ..settings import Settings
from .exceptions import (
    Busy,
    DataDirInUse,
    DiskFull,
    Failed,
    InsufficientMemory,
    NotFound,
    NotReady,
    StoreError,
    Unavailable,
)
from .facade import Store
from .files import LOCK_NAME, atomic_write, check_data_dir_free, lock_data_dir, unlock_data_dir
from .jobs import Job, Progress, Queue, Rate
from .records import ID_PATTERN, ID_RE, PREPARE_STAGES, Record, display_name, volume_id
from .recovery import INTERRUPTED, INTERRUPTED_SHADING
from .spectra import LRU, SpectrumCache, check_identity, prepared_choices
from .work import prepare_record

__all__ = [
    "Busy",
    "DataDirInUse",
    "DiskFull",
    "Failed",
    "ID_PATTERN",
    "ID_RE",
    "INTERRUPTED",
    "INTERRUPTED_SHADING",
    "InsufficientMemory",
    "Job",
    "LOCK_NAME",
    "LRU",
    "NotFound",
    "NotReady",
    "PREPARE_STAGES",
    "Progress",
    "Queue",
    "Rate",
    "Record",
    "Settings",
    "SpectrumCache",
    "Store",
    "StoreError",
    "Unavailable",
    "atomic_write",
    "check_data_dir_free",
    "check_identity",
    "display_name",
    "lock_data_dir",
    "prepare_record",
    "prepared_choices",
    "release_memory",
    "unlock_data_dir",
    "volume_id",
]
