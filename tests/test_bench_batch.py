"""Smoke test of ``python -m bench.batch --quick`` (a 24^3 phantom, two tiny Dask clusters): it
runs end to end and writes its JSON and Markdown with sane numbers.  The full benchmark never
runs here (see bench/README.md)."""

import json

import numpy as np
import pytest

pytest.importorskip("distributed")
pytest.importorskip("zarr")


def test_batch_quick(tmp_path):
    import os

    from bench import batch as bb

    environ = dict(os.environ)
    bb.main(["--quick", "--out", str(tmp_path)])
    assert dict(os.environ) == environ  # its LocalClusters' nannies leave nothing behind (EnvironKept)
    r = json.loads((tmp_path / "batch-quick.json").read_text())
    assert (tmp_path / "batch-quick.md").read_text().startswith("## Batches of views")
    assert r["command"].endswith("--quick") and r["machine"]["commit"]
    assert len(r["in_process"]) == 4
    for row in r["in_process"]:
        for k in ("loop", "threads=1", "threads=2", "threads=2 k1", "threads=3", "ms_total", "ms_kernel", "ms_fft"):
            assert np.isfinite(row[k]) and row[k] > 0, k
    dask = [row for row in r["dask"] if row["workers"]]
    assert {row["workers"] for row in dask} == {1, 2}
    for row in dask:
        assert row["views_per_s"] > 0 and row["chunks"] == 6 and row["overhead_s_per_chunk"] >= 0
    p = r["paper"]
    assert p["workers"] == 100 and p["views"] == 10**6 and p["result_bytes_per_view"] == 256 * 256 * 4
    assert p["compute_views_per_s"] > 0 and p["write_GBps_needed"] > 0
    # the spectrum of a 400^3 map in float16 at `balanced` (padding 1.25 -> 500^3, halo 4)
    assert bb.spectrum_bytes(400) == (500 * 500 * 504 + 8) * 2
