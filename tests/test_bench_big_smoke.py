"""Smoke test of ``python -m bench.big --quick`` (tiny CThead-like volumes): it runs end to end,
writes its JSON and Markdown, and its numbers are real.  Its measuring processes
(``common.run_fresh``: a fresh interpreter each) are forked here from the session's
pre-imported Python (fvr_numba.testing.forked): the same code, without eight interpreter
starts."""

import json

import numpy as np

from bench import big, common


def test_big_quick(tmp_path, forked, monkeypatch):
    runs = []

    def run_forked(code, timeout=1800.0):  # common.run_fresh's contract, forked
        r = forked.run_code(code, cwd=common.ROOT, timeout=timeout)
        runs.append(r.returncode)
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    monkeypatch.setattr(common, "run_fresh", run_forked)
    big.main(["--quick", "--out", str(tmp_path)])
    assert len(runs) == 8  # q1: a prepare, an rfftn, the views; q2: in RAM and to a file, and the views
    r = json.loads((tmp_path / "big-quick.json").read_text())
    assert (tmp_path / "big-quick.md").read_text().startswith("## ")
    assert r["command"].endswith("--quick") and r["machine"]["commit"]
    assert {row["out"] for row in r["rows"]} == {"RAM", "file"}
    for row in r["rows"]:
        assert row["prepare_s"] > 0 and row["rfftn_s"] > 0 and np.isfinite(row["ratio"])
        assert row["peak_rss"] > row["rss_before"] > 0 and row["est_peak"] > 0 and row["est_s"] > 0
        assert set(row["passes"]) == {"pass0_1", "pass2", "pass3", "pass4"}
        if row["out"] == "file":
            assert row["file_bytes"] == row["est_file_bytes"]
    assert len(r["views"]) == 12 and all(v["ms"] > 0 and v["finite"] for v in r["views"])
    # the slab-wise resampling is scipy.ndimage.zoom(order=1)
    import scipy.ndimage as ndi

    src = np.random.default_rng(0).random((5, 7, 6)) * 1000
    p = big.resample_linear(src, (9, 11, 13), "float32", tmp_path / "z.npy", planes=2)
    assert np.allclose(np.load(p), ndi.zoom(src, (9 / 5, 11 / 7, 13 / 6), order=1), atol=1e-3)
