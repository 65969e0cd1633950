"""The format table (fvr_numba.io.formats): the names, the list of formats in docs/formats.md and the
service's ``format=`` values all come from it, and a new format is one more row."""

from __future__ import annotations

import inspect
import zipfile
from pathlib import Path

import numpy as np
import pytest

from fvr_numba import io as fio
from fvr_numba.io import formats

README = Path(__file__).resolve().parents[1] / "docs" / "formats.md"
NAMES = ("npy", "npz", "nrrd", "raw", "nii", "nii.gz", "mrc", "dicom", "stack", "tiff", "atlas", "zarr")


def test_names_in_table_order():
    assert fio.format_names() == NAMES
    assert fio.FORMATS == NAMES


def test_readme_formats_table_is_the_generated_one():
    lines = README.read_text(encoding="utf-8").split("\n")
    start = lines.index("## Formats")
    while not lines[start].startswith("|"):
        start += 1
    end = start
    while lines[end].startswith("|"):
        end += 1
    assert "\n".join(lines[start:end]) + "\n" == fio.formats_markdown(), (
        "docs/formats.md's '## Formats' table differs from fvr_numba.io.formats_markdown(): paste its output"
    )


def test_rows_are_consistent():
    suffixes = [s for row in formats.TABLE for s in row.suffixes]
    suffixes += [s for c in formats.CONTAINERS for s in c.suffixes]
    suffixes += [s for row in formats.TABLE if row.refuse for s in row.refuse[0]]
    assert len(set(suffixes)) == len(suffixes)
    assert all(s.startswith(".") and s == s.lower() for s in suffixes)
    # no suffix ends another, so matching does not depend on the rows' order
    assert not [(a, b) for a in suffixes for b in suffixes if a != b and b.endswith(a)]
    names = set(NAMES)
    for row in formats.TABLE:
        params = inspect.signature(row.read).parameters
        assert "max_voxels" in params and all(p in params for p in row.params), row.name
        # every row carries its header reader, taking what its reader takes
        params = inspect.signature(row.header).parameters
        assert "max_voxels" in params and all(p in params for p in row.params), row.name
        assert row.header.__module__ == row.read.__module__, row.name  # one owner per format
        assert set(row.inside) <= {c.name for c in formats.CONTAINERS}, row.name
    for c in formats.CONTAINERS:
        assert {c.otherwise, c.by_magic} | ({c.unreadable} - {None}) | ({c.by_name} if c.suffixes else set()) <= names
    with pytest.raises(ValueError, match="unknown reader parameters"):
        formats.Format("x", fio.read_npy, params=("colour",))


def test_service_format_values_are_the_table(tmp_path):
    from fvr_numba.service.app import create_app
    from fvr_numba.service.settings import Settings

    spec = create_app(Settings(data_dir=tmp_path / "data", demo=False)).openapi()
    post = spec["paths"]["/api/volumes"]["post"]
    (param,) = [p for p in post["parameters"] if p["name"] == "format"]
    enums = [s.get("enum") for s in param["schema"].get("anyOf", [param["schema"]]) if s.get("enum")]
    assert enums == [list(NAMES)]


def test_unsupported_message_lists_the_table():
    with pytest.raises(fio.UnsupportedFormatError) as info:
        fio.detect_format("notes.txt", b"hello")
    assert str(info.value) == (
        "unsupported file 'notes.txt': expected .npy, .npz, .nrrd, .raw, .nii, .nii.gz, "
        ".mrc, .tif, a .zip of DICOM slices, a .zip/.tar(.gz) of slices, or a .zarr store"
    )


def test_a_new_format_is_one_row(monkeypatch, tmp_path):
    """An N5-like row (a directory store, or a zipped one; the zarr row is a real one) plugs into naming, sniffing,
    reading, the names, the message and the README table without touching anything else."""
    calls = []

    def read_store(path, *, max_voxels, spacing=None):
        calls.append((Path(path).name, max_voxels, spacing))
        return np.zeros((2, 3, 4), np.uint8), {"format": "n5", "spacing": (1.0, 1.0, 1.0), "dtype": "uint8"}

    def is_store(directory: Path) -> bool:
        return (directory / "attributes.json").is_file() and (directory / "n5.marker").is_file()

    def in_zip(zf: zipfile.ZipFile) -> bool:
        return any(n.rsplit("/", 1)[-1] == "n5.marker" for n in zf.namelist())

    def header(path, *, max_voxels, spacing=None):
        calls.append(("header", Path(path).name, max_voxels))
        return fio.Header((2, 3, 4), np.dtype(np.uint8), 12345)

    row = formats.Format(
        "n5",
        read_store,
        params=("spacing",),
        header=header,
        suffixes=(".n5", ".n5.zip"),
        store=is_store,
        inside={"zip": in_zip},
        expect="an .n5 store",
        label="`.n5`",
        notes="a store",
    )
    monkeypatch.setattr(formats, "TABLE", formats.TABLE + (row,))

    assert fio.format_names() == NAMES + ("n5",)
    assert fio.detect_format("scan.n5") == "n5" and fio.detect_format("Scan.N5.zip") == "n5"
    assert fio.formats_markdown().endswith("| `.n5` | a store |\n")
    with pytest.raises(fio.UnsupportedFormatError, match=r"of slices, a \.zarr store, or an \.n5 store$"):
        fio.detect_format("notes.txt")

    store = tmp_path / "volume"  # a store by its contents, whatever its name
    store.mkdir()
    (store / "attributes.json").write_text("{}")
    (store / "n5.marker").write_text("")
    assert fio.sniff_format(store, "volume") == "n5"
    vol, meta = fio.read_volume(store, spacing="2,1,1", max_voxels=1000.0)
    assert vol.shape == (2, 3, 4) and meta["spacing"] == (2.0, 1.0, 1.0)
    assert calls == [("volume", 1000, (2.0, 1.0, 1.0))]

    # its header reader is the row's: read_header and predict_read_bytes loop over the table
    calls.clear()
    assert fio.read_header(store, name="volume") == {"format": "n5", "shape": [2, 3, 4], "dtype": "uint8", "voxels": 24}
    assert fio.predict_read_bytes(store, name="volume", max_voxels=99) == 12345
    assert calls == [("header", "volume", fio.DEFAULT_MAX_VOXELS), ("header", "volume", 99)]

    zipped = tmp_path / "upload.zip"  # a zipped store: its metadata claims it before the stack's loose test
    with zipfile.ZipFile(zipped, "w") as zf:
        zf.writestr("volume/n5.marker", "")
        zf.writestr("volume/0.0.0", b"\1\2\3")
    assert fio.sniff_format(zipped, "upload.zip") == "n5"

    empty = tmp_path / "empty"  # a directory no row claims fails as it always has
    empty.mkdir()
    with pytest.raises(IsADirectoryError):
        fio.sniff_format(empty, "empty")


def test_header_is_a_loop_over_the_table():
    """io/header.py keeps no registry of its own and reaches into no reader: it imports the table
    (whose rows carry the header readers) and the shared plumbing only."""
    import ast

    tree = ast.parse(Path(formats.__file__).with_name("header.py").read_text(encoding="utf-8"))
    sources = {(n.level, n.module) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level}
    assert sources <= {(1, "formats"), (1, "_common"), (2, "errors"), (2, "parsing")}, sources
    assert fio.HEADER_FORMATS == tuple(r.name for r in formats.TABLE if r.header_shape)


def test_public_functions_have_numpydoc():
    """Every public function of the io package (and the parsers) documents its parameters, what
    it returns and, for readers and parsers, what it raises (numpydoc sections)."""
    import importlib
    import pkgutil
    import re

    mods = [fio, importlib.import_module("fvr_numba.parsing")]
    mods += [
        importlib.import_module(f"fvr_numba.io.{m.name}")
        for m in pkgutil.iter_modules(fio.__path__)
        if not m.name.startswith("_")
    ]
    missing = []
    for mod in mods:
        for name, f in vars(mod).items():
            if name.startswith("_") or not inspect.isfunction(f) or f.__module__ != mod.__name__:
                continue
            doc = inspect.getdoc(f) or ""
            params = [p for p in inspect.signature(f).parameters]
            need = ["Returns"] + (["Parameters"] if params else [])
            if name.startswith(("read_", "parse_", "detect_", "sniff_", "open_", "archive_", "load_")):
                need.append("Raises")
            missing += [f"{mod.__name__}.{name}: {s}" for s in need if f"\n{s}\n{'-' * len(s)}\n" not in doc]
            missing += [
                f"{mod.__name__}.{name}: parameter {p}"
                for p in params
                if not re.search(rf"^(\*\*?)?{re.escape(p)}( :|$)", doc, re.M)
            ]
    assert not missing, missing


def test_cli_help_lists_the_table():
    """`fvr render --help` names the formats from the table (argparse may rewrap the line)."""
    from fvr_numba.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    help_text = " ".join(sub.choices["render"].format_help().split())
    assert fio.formats_text() in help_text and "a .zarr store" in help_text
