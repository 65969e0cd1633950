"""The ``fvr`` command line, run as a user would (``python -m fvr_numba.cli``, a process of its
own, forked from one that imported fvr_numba already: :mod:`fvr_numba.testing.forked`)."""

import json

import numpy as np
import pytest
from PIL import Image

pytestmark = pytest.mark.timeout(300)


_FORKED = []


@pytest.fixture(scope="module", autouse=True)
def _forker(forked):
    """The module's forking parent, for :func:`fvr`."""
    _FORKED.append(forked)
    yield
    _FORKED.remove(forked)


def fvr(*args, check=True):
    r = _FORKED[-1].run(["-m", "fvr_numba.cli", *map(str, args)], timeout=240)
    if check:
        assert r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (20, 24, 28)], indexing="ij")
    v = ((x / 0.8) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1).astype(np.int16) * 200
    p = tmp_path_factory.mktemp("cli") / "ell.npy"
    np.save(p, v)
    return p


def test_info(volume):
    out = json.loads(fvr("info", volume, "--json").stdout)
    assert out["shape_zyx"] == [20, 24, 28] and out["dtype"] == "int16" and out["max"] == 200.0
    demo = json.loads(fvr("info", "demo", "--json").stdout)
    assert demo["shape_zyx"] == [93, 64, 64] and demo["spacing_zyx"] == [1.5, 3.2, 3.2]
    assert "shape_zyx" in fvr("info", volume).stdout
    # the model's prediction, plain and with shading, before anything is prepared
    pred = out["prepare"]
    assert pred["quality"] == "balanced" and 0 < pred["plain"]["peak_bytes"] < pred["shading"]["peak_bytes"]
    assert 0 < pred["plain"]["spectrum_bytes"] < pred["shading"]["spectrum_bytes"] and pred["shading"]["seconds"] > 0


def test_info_from_the_header_alone(volume, tmp_path):
    """--header-only predicts from the header without reading a voxel: a body too short for its
    header does not matter then (read, it is an error)."""
    cut = tmp_path / "cut.npy"
    cut.write_bytes(volume.read_bytes()[:200])
    out = json.loads(fvr("info", cut, "--header-only", "--json", "--quality", "fast").stdout)
    assert out["header_only"] and out["shape_zyx"] == [20, 24, 28] and "min" not in out
    assert out["prepare"]["quality"] == "fast" and out["prepare"]["shading"]["peak_bytes_to_file"] > 0
    r = fvr("info", cut, check=False)  # the prediction is printed first, then reading fails
    assert "prepare shading" in r.stdout and "peak memory" in r.stdout
    assert r.returncode == 2 and "truncated" in r.stderr


def test_render_grey_and_lit(volume, tmp_path):
    out = tmp_path / "a.png"
    r = fvr("render", volume, "-o", out, "--azimuth", 30, "--elevation", 15, "--size", 64)
    assert "render" in r.stderr
    im = np.asarray(Image.open(out))
    assert im.shape == (64, 64) and im.max() > 200
    lit = tmp_path / "lit.png"
    fvr(
        "render",
        volume,
        "-o",
        lit,
        "--size",
        48,
        "--light",
        "right:red",
        "--light",
        "top:33ff33",
        "--ambient",
        "0.2",
        "--depth-cue",
        "0.3",
    )
    assert np.asarray(Image.open(lit)).shape == (48, 48, 3)
    xr = tmp_path / "x.jpg"
    fvr("render", volume, "-o", xr, "--size", 40, "--mode", "xray")
    assert Image.open(xr).format == "JPEG"
    floats = tmp_path / "f.npy"
    fvr("render", volume, "-o", floats)
    img = np.load(floats)
    vol = np.load(volume).astype(np.float64)
    assert img.dtype == np.float32 and img.sum() == pytest.approx(vol.sum(), rel=1e-3)


def test_turntable(volume, tmp_path):
    out = tmp_path / "turn.gif"
    r = fvr("turntable", volume, "-n", 6, "-o", out, "--size", 40)
    assert "6/6" in r.stderr  # the progress bar reached the end
    im = Image.open(out)
    assert im.format == "GIF" and im.n_frames == 6 and im.size == (40, 40)
    frames = []
    for i in range(im.n_frames):
        im.seek(i)
        frames.append(np.asarray(im.convert("L"), dtype=int))
    assert np.abs(frames[0] - frames[1]).mean() > 0.5  # it turns


def test_raw_and_errors(volume, tmp_path):
    raw = tmp_path / "v.raw"
    raw.write_bytes(np.load(volume).astype(">u2").tobytes())
    out = json.loads(
        fvr("info", raw, "--shape", "20,24,28", "--dtype", "uint16", "--byteorder", "big", "--json").stdout
    )
    assert out["max"] == 200.0
    bad = fvr("info", raw, "--shape", "20,24,29", check=False)
    assert bad.returncode == 2 and "needs exactly" in bad.stderr and "Traceback" not in bad.stderr
    missing = fvr("render", tmp_path / "nope.npy", "-o", tmp_path / "x.png", check=False)
    assert missing.returncode == 2 and "no such file" in missing.stderr
    lights = fvr("render", volume, "-o", tmp_path / "x.png", "--light", "right:zzz", check=False)
    assert lights.returncode == 2 and "colour" in lights.stderr
    assert "--data-dir" in fvr("serve", "--help").stdout


def test_render_drr(tmp_path, capsys):
    """fvr render --drr: I/I0 of a CT in HU (.npy as the core renders it; images 1 - I/I0, attenuation
    bright); --kev or --mu-water, --bone; the DRR options' errors exit 2 with a sentence."""
    import fvr_numba
    from fvr_numba import cli, drr, imaging
    from fvr_numba.testing import phantoms

    ct = phantoms.ct_box((20, 24, 22), seed=4).astype(np.float32)
    p = tmp_path / "ct.npy"
    np.save(p, ct)
    out = tmp_path / "drr.npy"
    r = fvr(
        "render",
        p,
        "--drr",
        "--kev",
        80,
        "--bone",
        "300,2",
        "-o",
        out,
        "--size",
        32,
        "--azimuth",
        20,
        "--spacing",
        "1.2,0.8,1",
        "--json",
    )
    info = json.loads(r.stdout)
    assert "DRR" in r.stderr and info["units"] == "hu" and info["bone"] == [300.0, 2.0]
    assert info["mu_water"] == drr.mu_water_at(80)
    img = np.load(out)
    spec = fvr_numba.prepare(ct, units="hu", bone=(300, 2.0), spacing=(1.2, 0.8, 1.0))
    want = fvr_numba.render(
        spec, fvr_numba.View(20, 0, 0), 32, pixel_size=info["pixel_size"], drr=True, mu_water=drr.mu_water_at(80)
    )
    assert img.dtype == np.float32 and np.array_equal(img, want) and img.max() <= 1.0 and img.min() > 0
    png = tmp_path / "drr.png"
    assert (
        cli.main(
            [
                "render",
                str(p),
                "--drr",
                "--kev",
                "80",
                "--bone",
                "300,2",
                "-o",
                str(png),
                "--size",
                "32",
                "--azimuth",
                "20",
                "--spacing",
                "1.2,0.8,1",
            ]
        )
        == 0
    )
    assert np.array_equal(np.asarray(Image.open(png)), imaging.to_uint8(img, mode="drr")[0])
    for argv, needle in (
        (["--mu-water", "0.02"], "need --drr"),
        (["--drr", "--kev", "80", "--mu-water", "0.02"], "not both"),
        (["--drr", "--units", "none"], "--units hu"),
        (["--bone", "200,2"], "--bone"),
        (["--drr", "--ambient", "0.2"], "ambient"),
        (["--drr", "--mode", "xray"], "--mode"),
        (["--drr", "--kev", "10"], "kev"),
        (["--drr", "--bone", "1,2,3"], "--bone"),
    ):
        capsys.readouterr()
        assert cli.main(["render", str(p), "-o", str(tmp_path / "x.png"), *argv]) == 2, argv
        assert needle in capsys.readouterr().err, argv
    # --units hu without --drr: the line integrals of max(HU + 1000, 0)
    assert cli.main(["render", str(p), "--units", "hu", "-o", str(tmp_path / "h.npy")]) == 0
    h = np.load(tmp_path / "h.npy")
    assert h.sum() == pytest.approx(drr.hu_to_h(ct).astype(np.float64).sum(), rel=2e-3)


def test_help_shows_defaults_examples_and_environment():
    """Every subcommand's --help describes each option, shows its default and an example;
    `fvr serve --help` lists the environment variables."""
    import argparse

    from fvr_numba import cli

    ap = cli.build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        assert all(a.help for a in p._actions), (name, [a.dest for a in p._actions if not a.help])
        text = p.format_help()
        assert "examples:\n  fvr " + name in text, name
    render = sub.choices["render"].format_help()
    assert "(default: 1.0)" in render and "(default: balanced)" in render and "(default: auto)" in render
    serve = fvr("serve", "--help").stdout
    for var in ("FVR_MEMORY_MB", "FVR_RENDER_MB", "FVR_TOKEN", "FVR_KEEP_ALIVE_SECONDS", "FVR_DATA_DIR"):
        assert var in serve, var


def test_errors_speak_the_command_line(tmp_path, monkeypatch, capsys):
    """The readers' and the core's keyword spellings come out as flags; a missing optional
    package is one line, before any work."""
    import importlib.util

    from fvr_numba import cli

    assert cli.cli_words("give shape=113,256,256 dtype=uint16 byteorder=big") == (
        "give --shape 113,256,256 --dtype uint16 --byteorder big"
    )
    assert cli.cli_words("choose another output or pass overwrite=True") == "choose another output or pass --overwrite"
    assert cli.cli_words("prepare the volume with units='hu'") == "prepare the volume with --units hu"
    raw = tmp_path / "slices.tar"
    import tarfile

    with tarfile.open(raw, "w") as t:
        for k in range(3):
            data = np.arange(16 * 16, dtype=">u2").tobytes()
            info = tarfile.TarInfo(f"ct/slice.{k + 1}")
            info.size = len(data)
            import io

            t.addfile(info, io.BytesIO(data))
    r = fvr("info", raw, check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--shape 3,16,16 --dtype uint16 --byteorder" in r.stderr and "shape=" not in r.stderr, r.stderr
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "zarr" else real(n, *a))
    assert cli.main(["batch", "demo", "--orbit", "4", "-o", str(tmp_path / "v.zarr")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fvr batch needs zarr" in err and "pip install" in err
    assert not (tmp_path / "v.fvr").exists()  # nothing was prepared
