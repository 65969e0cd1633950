"""Smoke test of ``python -m bench.big --quick`` (tiny CThead-like volumes, fresh processes):
it runs end to end, writes its JSON and Markdown, and its numbers are real."""
import json

import numpy as np

from bench import big


def test_big_quick(tmp_path):
    big.main(["--quick", "--out", str(tmp_path)])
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
