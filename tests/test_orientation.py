"""Patient orientation of a view (fvr_numba.orientation): the letters of the image's row and
column directions, at axis views and oblique ones against the rotation matrix; the readers'
``frame``; and one object stored as an axial DICOM series, a sagittal one and a radiological
NIfTI giving the same letters and the same picture for the same view, with the anatomy where
the letters say it is.
"""

import itertools

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import io as fio
from fvr_numba import orientation as orient
from fvr_numba.testing.containers import three_containers

LETTER = {(0, 1): "L", (0, -1): "R", (1, 1): "P", (1, -1): "A", (2, 1): "H", (2, -1): "F"}
AXIS = {(0, 1): "+x", (0, -1): "-x", (1, 1): "+y", (1, -1): "-y", (2, 1): "+z", (2, -1): "-z"}


def _axis_rotations():
    """The 24 proper rotations that map world axes onto world axes."""
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            for col, (row, s) in enumerate(zip(perm, signs)):
                R[row, col] = s
            if np.linalg.det(R) > 0:
                yield R


def _expected(vec, names, threshold=orient.THRESHOLD):
    """An independent spelling of the rule: every axis whose component is the largest or over
    the threshold, largest first."""
    v = np.asarray(vec, float)
    main = int(np.argmax(np.abs(v)))
    keep = [i for i in range(3) if i == main or abs(v[i]) > threshold]
    keep.sort(key=lambda i: -abs(v[i]))
    return "".join(names[(i, 1 if v[i] > 0 else -1)] for i in keep)


def test_axis_views_match_the_matrix():
    rots = list(_axis_rotations())
    assert len(rots) == 24
    for R in rots:
        view = fvr.View.from_matrix(R)
        rows, cols = orient.patient_orientation(view)
        for name, col in ((rows, R[:, 0]), (cols, R[:, 1])):
            i = int(np.flatnonzero(col)[0])
            assert name == LETTER[(i, int(col[i]))], (R, name)
        assert orient.axes_orientation(R) == (
            AXIS[(int(np.flatnonzero(R[:, 0])[0]), int(R[:, 0].sum()))],
            AXIS[(int(np.flatnonzero(R[:, 1])[0]), int(R[:, 1].sum()))],
        )
        # the angles round-trip through View: the same letters from the angles alone
        assert fvr.View(view.azimuth, view.elevation, view.roll).patient_orientation() == (rows, cols)


def test_known_views():
    # axial from the feet (radiological): patient left on the image's right, anterior at the top
    assert fvr.View(0, 0, 0).patient_orientation() == ("L", "P")
    assert fvr.View(0, 0, 0).patient_orientation(anatomical=False) == ("+x", "+y")
    # the page's anatomical presets: coronal from the front, sagittal from the patient's left
    assert fvr.View(0, -90, 0).patient_orientation() == ("L", "F")
    assert fvr.View(-90, 0, 90).patient_orientation() == ("P", "F")
    # turning about the screen's vertical axis tilts the rows towards the feet
    assert fvr.View(10, 0, 0).patient_orientation() == ("L", "P")  # sin 10 deg = 0.17: one letter
    assert fvr.View(14, 0, 0).patient_orientation() == ("L", "P")
    assert fvr.View(15, 0, 0).patient_orientation() == ("LF", "P")  # sin 15 deg = 0.26 > 0.25
    assert fvr.View(45, 0, 0).patient_orientation() == ("LF", "P")  # a tie: x before z
    assert fvr.View(-60, 0, 0).patient_orientation() == ("HL", "P")
    assert fvr.View(30, 20, 0).patient_orientation() == ("LF", "PH")
    assert fvr.View(30, 20, 0).patient_orientation(False) == ("+x-z", "+y+z")
    # an oblique view with all three components in the row direction: U = (0.83, 0.45, -0.32)
    view = fvr.View(35, 25, 30)
    assert np.allclose(view.U, (0.830, 0.453, -0.324), atol=2e-3)
    assert view.patient_orientation()[0] == "LPF" == _expected(view.U, LETTER)


def test_oblique_views_match_the_matrix():
    rng = np.random.default_rng(16)
    seen = set()
    for _ in range(400):
        az, el, roll = rng.uniform(-180, 180), rng.uniform(-90, 90), rng.uniform(-180, 180)
        view = fvr.View(az, el, roll)
        R = view.matrix
        rows, cols = view.patient_orientation()
        assert rows == _expected(R[:, 0], LETTER) and cols == _expected(R[:, 1], LETTER), (az, el, roll)
        assert orient.axes_orientation(view) == (_expected(R[:, 0], AXIS), _expected(R[:, 1], AXIS))
        # the main letter is that of the largest component, with its sign
        i = int(np.argmax(np.abs(R[:, 0])))
        assert rows[0] == LETTER[(i, int(np.sign(R[i, 0])))]
        seen.add((len(rows), len(cols)))
    assert {(1, 1), (2, 2), (3, 3)} <= seen  # axis-like, oblique and doubly oblique all occur


def test_threshold_opposite_edges_and_header():
    assert orient.direction_names((0.9, 0.3, -0.2)) == "LP"
    assert orient.direction_names((0.9, 0.3, -0.2), threshold=0.1) == "LPF"
    assert orient.direction_names((0.9, 0.3, -0.2), threshold=0.5) == "L"
    assert orient.direction_names((-0.2, 0.3, 0.9), orient.AXIS_NAMES) == "+z+y"
    assert orient.opposite("LPH") == "RAF" and orient.opposite("+x-z") == "-x+z"
    assert orient.edge_labels(("L", "P")) == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
    assert orient.header_value(("LF", "P")) == "LF\\P"
    for bad in ((0, 0, 0), (np.nan, 1, 0)):
        with pytest.raises(ValueError):
            orient.direction_names(bad)
    with pytest.raises(ValueError):
        orient.patient_orientation(np.ones((3, 3)))  # not a rotation


# ---------------------------------------------------------------------------- one object, three containers
def _containers(tmp_path):
    pytest.importorskip("pydicom")
    pytest.importorskip("nibabel")
    return three_containers(tmp_path)


def test_readers_frame(tmp_path):
    v, spacing, files = _containers(tmp_path)
    for name, path in files.items():
        vol, meta = fio.read_volume(path)
        assert meta["frame"] == "LPS", name
        assert np.array_equal(vol, v), name
        assert meta["spacing"] == pytest.approx(spacing), name
    np.save(tmp_path / "plain.npy", v)
    assert fio.read_volume(tmp_path / "plain.npy")[1]["frame"] is None
    nx_, ny_, nz_ = v.shape[2], v.shape[1], v.shape[0]
    for space, frame in (
        ("space: left-posterior-superior\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n", "LPS"),
        ("space: RAS\nspace directions: (-1,0,0) (0,-1,0) (0,0,1)\n", "LPS"),
        ("space: 3D-right-handed\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n", None),
        ("spacings: 1 1 1\n", None),
    ):
        hdr = (
            f"NRRD0005\ntype: short\ndimension: 3\nsizes: {nx_} {ny_} {nz_}\nendian: little\nencoding: raw\n{space}\n"
        ).encode()
        (tmp_path / "a.nrrd").write_bytes(hdr + v.astype("<i2").tobytes())
        assert fio.read_volume(tmp_path / "a.nrrd")[1]["frame"] == frame, space
    # a NIfTI without sform/qform codes has no patient frame
    nib = pytest.importorskip("nibabel")
    img = nib.Nifti1Image(np.ascontiguousarray(v.transpose(2, 1, 0)), None)
    img.set_sform(np.eye(4), code=0)
    img.set_qform(np.eye(4), code=0)
    nib.save(img, tmp_path / "none.nii")
    assert fio.read_volume(tmp_path / "none.nii")[1]["frame"] is None


@pytest.mark.parametrize(
    "angles, rows, cols, where",
    [
        # where: (image direction, feature) -- the feature's blob lies on that side of the image
        ((0, -90, 0), "L", "F", [("right", "left block"), ("up", "head rod")]),  # coronal, from the front
        ((-90, 0, 90), "P", "F", [("up", "head rod")]),  # sagittal, from the left: the block is towards us
        ((0, 0, 0), "L", "P", [("right", "left block")]),  # axial from the feet
        ((25, -80, 10), None, None, [("right", "left block")]),  # oblique: letters from the matrix
    ],
)
def test_same_letters_same_picture_across_containers(tmp_path, angles, rows, cols, where):
    v, spacing, files = _containers(tmp_path)
    view = fvr.View(*angles)
    want = view.patient_orientation()
    if rows is not None:
        assert want == (rows, cols)
    images = {}
    for name, path in files.items():
        vol, meta = fio.read_volume(path)
        assert meta["frame"] == "LPS"
        assert fvr.View(*angles).patient_orientation(anatomical=meta["frame"] == "LPS") == want, name
        spec = fvr.prepare(vol.astype(np.float32), quality="fast", spacing=meta["spacing"])
        images[name] = fvr.render(spec, view, (48, 48), pixel_size=1.0)
    for name, img in images.items():
        # (the NIfTI keeps its spacing in float32: 0.9 is 0.89999998 there)
        assert np.allclose(img, images["axial"], atol=1e-2 * np.abs(images["axial"]).max()), name
    # the features are where the letters say: a feature at the patient's Left appears on the
    # image's side whose edge label holds L
    edges = orient.edge_labels(want)
    img = images["axial"]
    for direction, feature in where:
        letter = {"left block": "L", "head rod": "H"}[feature]
        # project the feature's centre (world mm) onto the image plane: u along U, v along W
        centre = {"left block": (0.775 * 24 / 2 * 0.9, 0.0, 0.0), "head rod": (0.0, 0.0, 0.775 * 20 / 2 * 1.2)}[feature]
        u, w = float(np.dot(centre, view.U)), float(np.dot(centre, view.W))
        side = {"right": u > 0 and abs(u) > abs(w), "up": w < 0 and abs(w) > abs(u)}[direction]
        assert side, (feature, u, w)
        edge = {"right": "right", "up": "top"}[direction]
        assert edges[edge][0] == letter, (feature, edges)
        # and the rendered picture agrees: the feature's pixels are brighter on that side
        mask = np.zeros_like(img, dtype=bool)
        j0, i0 = int(round(w + 23.5)), int(round(u + 23.5))
        mask[max(j0 - 2, 0) : j0 + 3, max(i0 - 2, 0) : i0 + 3] = True
        mirror = np.zeros_like(mask)
        mirror[max(47 - j0 - 2, 0) : 47 - j0 + 3, max(47 - i0 - 2, 0) : 47 - i0 + 3] = True
        assert img[mask].mean() > 1.3 * img[mirror].mean(), (feature, img[mask].mean(), img[mirror].mean())
