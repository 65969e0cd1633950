"""Smoke tests of the benchmark suite: each benchmark's ``--quick`` mode (tiny synthetic
volumes) runs end to end and writes its JSON and Markdown with the expected keys and sane
values.  The full benchmarks never run here (``python -m bench.<name>``, see bench/README.md).
The measuring processes of bench.core and bench.scaling (``common.run_fresh``: a fresh
interpreter each) are forked from the session's pre-imported Python (fvr_numba.testing.forked):
the same code, without the interpreter starts."""

import json

import numpy as np
import pytest

from bench import attack, common, core, floor, peers, scaling, table1


@pytest.fixture
def forked_fresh(forked, monkeypatch):
    """common.run_fresh in forked children; the list of their exit codes."""
    runs = []

    def run(code, timeout=1800.0):
        r = forked.run_code(code, cwd=common.ROOT, timeout=timeout)
        runs.append(r.returncode)
        assert r.returncode == 0, r.stderr[-3000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    monkeypatch.setattr(common, "run_fresh", run)
    return runs


def _load(out, name):
    p = out / f"{name}-quick.json"
    assert p.exists(), f"{p} not written"
    assert (out / f"{name}-quick.md").read_text().startswith("## ")
    return json.loads(p.read_text())


def _finite(x):
    return x is not None and np.isfinite(x)


def test_common_helpers():
    v = np.ones((3, 5, 9), np.float32)
    c = common.pad_cube_pow2(v)
    assert c.shape == (16, 16, 16) and c.sum() == v.sum()
    ts = common.alternate({"a": lambda: None, "b": lambda: None}, 3)
    assert len(ts["a"]) == len(ts["b"]) == 3
    assert common.verdict(1.0, 2.0) == "met" and common.verdict(3.0, 2.0) == "MISSED"
    assert common.verdict(3.0, 2.0, le=False) == "met"
    assert common.peak_rss_bytes() > 0 and common.rss_bytes() > 0


def test_core_quick(tmp_path, forked_fresh):
    core.main(["--quick", "--out", str(tmp_path)])
    assert forked_fresh == [0]
    r = _load(tmp_path, "core")
    for k in (
        "machine",
        "command",
        "prepare",
        "render",
        "bytes_per_voxel",
        "float16_vs_float32_db",
        "error_db_vs_reference",
        "cues",
        "checks",
    ):
        assert k in r
    assert r["machine"]["commit"] and r["command"].endswith("--quick")
    assert r["render"]["ms_median"] > 0 and r["render"]["fft_ms_median"] > 0
    assert r["prepare"]["peak_rss_bytes"] >= r["prepare"]["rss_before_prepare_bytes"] > 0
    assert 0 < r["render"]["large_fraction_mean"] <= 1
    # the renderer is accurate on the smoke volume too: the numbers are real, not placeholders
    assert r["error_db_vs_reference"]["max"] < -30
    assert r["float16_vs_float32_db"]["max"] < -40
    assert {c["verdict"] for c in r["checks"]} <= {"met", "MISSED", ""}


def test_floor_quick(tmp_path):
    floor.main(["--quick", "--out", str(tmp_path)])
    r = _load(tmp_path, "floor")
    ms = r["ms_median"]
    assert set(ms) == {"fft512", "render", "execute", "in_cache", "own_fft", "w3", "w4", "w3_in_cache"}
    assert all(v > 0 for v in ms.values())
    # the shrunk slice keeps the samples (the comparison is per sample, same code path)
    assert r["half_plane_samples_in_cache_mean"] >= r["half_plane_samples_mean"] > 0
    d = r["derived"]
    assert abs(d["render_over_fft512"] - ms["render"] / ms["fft512"]) < 1e-9
    assert _finite(d["ns_per_sample_thread"]) and _finite(d["view_if_in_cache_over_fft512"])


def test_peers_quick(tmp_path):
    peers.main(["--quick", "--out", str(tmp_path)])
    r = _load(tmp_path, "peers")
    names = {row["method"] for row in r["rows"]}
    assert {
        "fvr-numba fast",
        "fvr-numba balanced",
        "fvr-numba high",
        "fvr.render_spatial",
        "scipy affine_transform (order 1) + sum",
    } <= names
    for row in r["rows"]:
        assert row["ms"] > 0 and row["held_MB"] > 0
        assert row["err_db"] is None or _finite(row["err_db"])
    by = {row["method"]: row for row in r["rows"]}
    # the geometry of the naive route and of the exact FINUFFT slice match ours
    assert r["scipy_axis_view_vs_sum_db"] < -60
    fin = [row for name, row in by.items() if name.startswith("FINUFFT") and "1e-10" in name]
    if fin:
        assert fin[0]["err_db"] < -100
    assert by["fvr-numba balanced"]["err_db"] < -35
    assert len(r["targets"]) == 4


def test_table1_quick(tmp_path):
    table1.main(["--quick", "--out", str(tmp_path)])
    r = _load(tmp_path, "table1")
    assert len(r["rows"]) == 6  # phantom own size and 2^k cube, x fast, balanced, fast at -20 dB
    assert {row["version"] for row in r["rows"]} == {"own", "2^k cube"}
    for row in r["rows"]:
        for k in (
            "samples",
            "taps_non_adaptive",
            "taps_adaptive",
            "taps_ratio",
            "ms_freq_512",
            "ms_freq_own",
            "ms_spatial_512",
            "ms_spatial_own",
            "db_adaptive_vs_non",
            "db_adaptive_vs_ref",
        ):
            # (adaptive and non-adaptive images are the same, -inf dB apart, where no marks are
            # used: prepare computes none where render would ignore them)
            same = k == "db_adaptive_vs_non" and row["taps_ratio"] == 1 and row[k] == -np.inf
            assert _finite(row[k]) or same, k
        assert 0 < row["taps_ratio"] <= 1
        assert row["taps_non_adaptive"] >= row["samples"]
        assert row["db_adaptive_vs_ref"] < -25
    assert r["paper"][0]["data"] == "Head"


def test_scaling_quick(tmp_path, forked_fresh):
    scaling.main(["--quick", "--out", str(tmp_path)])
    assert forked_fresh and set(forked_fresh) == {0}
    r = _load(tmp_path, "scaling")
    assert [row["n"] for row in r["rows"]] == r["sizes"]
    for row in r["rows"]:
        for k in ("prepare_s", "prepare_peak_increase_GB", "bytes_per_voxel", "ms_freq_own", "ms_freq_512"):
            assert _finite(row[k]) and row[k] > 0, k
    assert "phantom" in r["exponents"]
    if r["plot"]:
        assert (tmp_path / "scaling-quick.png").stat().st_size > 1000


def test_attack_quick(tmp_path):
    """A live server attacked (cheap attacks only): every attack answered what it may, its peak
    RSS within the budget plus the server's own overhead, the canary served, SIGTERM in time,
    and a restart serves the reference views byte-identical."""
    attack.main(["--quick", "--out", str(tmp_path)])
    r = _load(tmp_path, "attack")
    rows = {row["attack"]: row for row in r["rows"]}
    assert {"zoom view", "absurd spacings", "bzip2 bomb", "idle connections", "SIGTERM"} <= set(rows)
    assert r["overhead_bytes"] > 50 << 20 and r["memory_mb"] == 600
    for name, row in rows.items():
        assert row["statuses"] and row["peak_rss_bytes"] > 0, name
        assert row["bound_bytes"] >= (600 << 20) + 50 * (1 << 20), name
        assert row["held"], (name, row)
    assert rows["zoom view"]["plan"].startswith("window")  # the magnified view took the window path
    assert rows["SIGTERM"]["in_flight"] and rows["SIGTERM"]["exit_s"] < 5
    assert rows["idle connections"]["connections_held_max"] >= 300 and not rows["idle connections"]["files_lost"]
    assert r["restart"]["references"] > 5 and r["restart"]["byte_identical"] == r["restart"]["references"]


def test_attack_verdicts():
    """An attack is 'held' only with every status expected, the peak within the bound, the server
    alive (and the canary served): each failure alone breaks it."""

    class Live:
        def alive(self):
            return True

    class Fake:
        live, bound, demo = Live(), 1000, "0" * 24

        def __init__(self, peak):
            self.peak = peak

        def reset_peak(self):
            pass

        def status(self, key):
            return self.peak

    def fn(status, **extra):
        return lambda srv: {"statuses": [("", status)], "expect": {200, 422}, **extra}

    assert attack.run_attack(Fake(900), "a", "b", fn(422), canary=False)["held"]
    assert not attack.run_attack(Fake(900), "a", "b", fn(500), canary=False)["held"]
    assert not attack.run_attack(Fake(1001), "a", "b", fn(200), canary=False)["held"]
    assert not attack.run_attack(Fake(900), "a", "b", fn(200, ok=False), canary=False)["held"]
    row = attack.run_attack(Fake(900), "a", "b", lambda srv: 1 / 0, canary=False)
    assert not row["held"] and "ZeroDivisionError" in row["statuses"][0][1]
    built = attack.with_payload(lambda: b"x" * 10, lambda srv, data: {"statuses": [("", len(data))], "expect": {10}})
    row = attack.run_attack(Fake(900), "a", "b", built, canary=False)
    assert row["held"] and row["payload_bytes"] == 10 and built.payload is None
