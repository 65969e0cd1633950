"""Poses: View constructors (matrices, angles, scipy rotations), pose files and generators, each
checked for its convention against ``volume.sum(axis)`` at the axes; bad poses refused."""

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

import fvr_numba as fvr
from fvr_numba import poses
from fvr_numba.testing import phantoms
from fvr_numba.testing.reference import db, reference_projection

SHAPE = (18, 20, 22)  # distinct lengths: a transposed or flipped image cannot pass


@pytest.fixture(scope="module")
def vol():
    return phantoms.smooth_blobs(SHAPE, seed=11, margin=3.0)


@pytest.fixture(scope="module")
def spec(vol):
    return fvr.prepare(vol, quality="high")


def axis_projection(vol, R):
    """The image of an axis-aligned R as a sum over a numpy axis, transposed and flipped by
    hand: pixel (j, i) holds the sum along V at u U + v W with u along columns, v along rows."""
    R = np.rint(R).astype(int)
    k_v = int(np.argmax(np.abs(R[:, 2])))  # world axis (x=0, y=1, z=2) of the view direction
    S = vol.sum(axis=2 - k_v)
    rest = [2 - k for k in range(3) if k != k_v]  # numpy axes kept, in numpy order (descending world)
    rest.sort()
    ku, kw = int(np.argmax(np.abs(R[:, 0]))), int(np.argmax(np.abs(R[:, 1])))
    order = [rest.index(2 - kw), rest.index(2 - ku)]
    img = np.transpose(S, order)
    if R[kw, 1] < 0:
        img = img[::-1]
    if R[ku, 0] < 0:
        img = img[:, ::-1]
    return img


def check_axis_view(spec, vol, R):
    img_ref = axis_projection(vol, R)
    img = fvr.render(spec, fvr.View.from_matrix(R), size=img_ref.shape)
    assert db(img, img_ref) <= -45, (np.rint(R), db(img, img_ref))


def test_axis_projection_helper_matches_the_readme(vol):
    # the README's anchor: View(0, 0, 0) at unit spacing is volume.sum(axis=0)
    assert np.array_equal(axis_projection(vol, np.eye(3)), vol.sum(axis=0))


# ---------------------------------------------------------------------------- View constructors
def test_view_constructors_agree():
    a = np.array([[30.0, 15.0, 10.0], [-120.0, 60.0, -45.0], [200.0, -80.0, 5.0]])
    vs = fvr.View.from_angles_array(a)
    assert isinstance(vs, list) and len(vs) == 3
    with pytest.warns(DeprecationWarning, match="from_angles_array"):
        assert fvr.View.from_angles(a) == vs  # the old spelling: an (N, 3) array -> a list
    assert fvr.View.from_angles(a[0]) == fvr.View(30, 15, 10)
    M = np.stack([v.matrix for v in vs])
    assert np.abs(fvr.view.angles_to_matrices(a) - M).max() < 1e-15
    for v, w in zip(vs, fvr.View.from_matrices(M)):  # a stack -> a list
        assert np.allclose(v.matrix, w.matrix, atol=1e-15)
    with pytest.warns(DeprecationWarning, match="from_matrices"):
        assert fvr.View.from_matrix(M) == fvr.View.from_matrices(M)
    rot = Rotation.from_matrix(M)
    for v, w in zip(vs, fvr.View.from_matrices(rot.as_matrix())):
        assert np.allclose(v.matrix, w.matrix, atol=1e-12)
    with pytest.warns(DeprecationWarning, match="from_matrices"):
        assert len(fvr.View.from_rotation(rot)) == 3
    one = fvr.View.from_rotation(rot[1])
    assert isinstance(one, fvr.View) and np.allclose(one.matrix, M[1], atol=1e-12)
    # the rotation takes the camera frame to the world: V = rot.apply(e_z)
    assert np.allclose(rot[1].apply([0, 0, 1]), one.V) and np.allclose(rot[1].apply([1, 0, 0]), one.U)
    assert np.allclose(vs[0].to_rotation().as_matrix(), M[0])
    # matrix is from_matrix's inverse direction: the angles come back
    w = fvr.View.from_matrix(vs[1].matrix)
    assert np.allclose([w.azimuth, w.elevation, w.roll], a[1])
    assert np.allclose(poses.to_angles(M), [[30, 15, 10], [-120, 60, -45], [-160, -80, 5]])
    with pytest.raises(TypeError, match="Rotation"):
        fvr.View.from_rotation(M)


@pytest.mark.parametrize(
    "bad, msg",
    [
        (np.full((2, 3, 3), np.nan), r"poses\[0\].*NaN"),
        (np.stack([np.eye(3), np.diag([1.0, 1.0, -1.0])]), r"poses\[1\] is not a rotation.*reflection"),
        (np.stack([np.eye(3), np.eye(3) + 1e-5]), r"poses\[1\] is not a rotation.*orthonormal"),
        (np.zeros((2, 3, 2)), r"shape \(N, 3, 3\)"),
        (np.zeros((0, 3, 3)), "no poses"),
    ],
)
def test_from_matrix_stack_refuses(bad, msg):
    with pytest.raises(ValueError, match=msg):
        fvr.View.from_matrices(bad)


def test_rotation_tolerance_is_1e6():
    R = fvr.View(10, 20, 30).matrix
    fvr.View.from_matrix(R + 5e-8)  # within 1e-6
    with pytest.raises(ValueError, match="not a rotation"):
        fvr.View.from_matrix(R * (1 + 3e-6))


@pytest.mark.parametrize(
    "bad, msg",
    [
        (np.array([[0.0, np.nan, 0.0]]), "finite"),
        (np.zeros((3, 4)), r"shape \(N, 3\)"),
        (np.zeros((0, 3)), "no poses"),
    ],
)
def test_from_angles_refuses(bad, msg):
    with pytest.raises(ValueError, match=msg):
        fvr.View.from_angles_array(bad)


# ---------------------------------------------------------------------------- conventions at the axes
AXIS_ANGLES = [(0, 0, 0), (90, 0, 0), (180, 0, 0), (-90, 0, 0), (0, -90, 0), (0, 90, 0), (0, 0, 90), (90, 0, 90)]


def test_pose_files_at_the_axes(tmp_path, spec, vol):
    a = np.array(AXIS_ANGLES, dtype=float)
    csv = tmp_path / "p.csv"
    csv.write_text("azimuth,elevation,roll\n# the axes\n" + "\n".join(",".join(map(str, r)) for r in a) + "\n\n")
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "m.npy", fvr.view.angles_to_matrices(a))
    Rs = [poses.load_poses(tmp_path / f) for f in ("p.csv", "a.npy", "m.npy")]
    for R in Rs[1:]:
        assert R.shape == (len(a), 3, 3) and np.abs(R - Rs[0]).max() < 1e-15
    for R in Rs[0]:
        check_axis_view(spec, vol, R)
    # the named anchors: +x is volume.sum(axis=2), +y (elevation -90) volume.sum(axis=1)
    assert np.allclose(Rs[0][1][:, 2], [1, 0, 0]) and np.allclose(Rs[0][4][:, 2], [0, 1, 0])


def test_save_poses_round_trip(tmp_path):
    R = poses.random_rotations(20, seed=3)
    poses.save_poses(tmp_path / "r.npy", R)
    assert np.array_equal(poses.load_poses(tmp_path / "r.npy"), R)
    poses.save_poses(tmp_path / "r.csv", R)
    assert (tmp_path / "r.csv").read_text().startswith("azimuth,elevation,roll\n")
    assert np.abs(poses.load_poses(tmp_path / "r.csv") - R).max() < 1e-13
    poses.save_poses(tmp_path / "v.csv", [fvr.View(1, 2, 3)])
    assert np.allclose(poses.to_angles(tmp_path / "v.csv"), [[1, 2, 3]])
    with pytest.raises(ValueError, match=".npy or .csv"):
        poses.save_poses(tmp_path / "r.txt", R)


def test_orbit_at_the_axes(spec, vol):
    R = poses.orbit(4)
    assert np.allclose(R[:, :, 2], [[0, 0, 1], [1, 0, 0], [0, 0, -1], [-1, 0, 0]], atol=1e-15)
    for k, r in enumerate(R):
        assert np.allclose(r, fvr.View(90 * k, 0, 0).matrix)
        check_axis_view(spec, vol, r)
    Rx = poses.orbit(4, axis="x")  # the view direction circles world x: +z, -y, -z, +y
    assert np.allclose(Rx[:, :, 2], [[0, 0, 1], [0, -1, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    for r in Rx:
        check_axis_view(spec, vol, r)
    Rz = poses.orbit(4, axis="z")
    assert np.allclose(Rz[:, :, 2] @ [0, 0, 1], 0, atol=1e-15)  # perpendicular to z
    for r in Rz:
        check_axis_view(spec, vol, r)
    e = poses.orbit(12, elevation=25, roll=5, start=10)
    assert np.allclose(e, fvr.view.angles_to_matrices([[10 + 30 * k, 25, 5] for k in range(12)]))
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    g = poses.orbit(7, axis=axis)
    assert np.allclose(g[:, :, 2] @ axis, 0, atol=1e-12)  # the direction circles the axis
    with pytest.raises(ValueError, match="axis"):
        poses.orbit(3, axis="w")
    with pytest.raises(ValueError, match=">= 1"):
        poses.orbit(0)


def test_directions_and_fibonacci_at_the_axes(spec, vol):
    d = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    R = poses.from_directions(d)
    assert np.allclose(R[:, :, 2], d, atol=1e-15)
    assert np.allclose(R[:, 1, 0], 0, atol=1e-15)  # roll 0: image columns stay in the x-z plane
    for r in R:
        check_axis_view(spec, vol, r)
    assert np.allclose(poses.fibonacci_sphere(1)[0], np.eye(3))  # one direction: +z, volume.sum(axis=0)
    n = 500
    F = poses.fibonacci_sphere(n)
    assert np.allclose(F[:, :, 2], poses.fibonacci_directions(n))
    V = F[:, :, 2]
    assert np.abs(V.mean(axis=0)).max() < 0.01  # even spread
    nearest = np.sort(V @ V.T, axis=1)[:, -2]
    ang = np.degrees(np.arccos(np.clip(nearest, -1, 1)))
    assert ang.max() < 2.0 * ang.min() + 1e-9  # no clusters, no holes
    with pytest.raises(ValueError, match="zero vector"):
        poses.from_directions([[0, 0, 0]])


def test_random_rotations_uniform_and_used_as_given(spec, vol):
    R = poses.random_rotations(4000, seed=7)
    assert np.array_equal(R, poses.random_rotations(4000, seed=7))
    # Haar measure: the rotation angle has density (1 - cos t)/pi on [0, pi]; directions even
    t = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert stats.kstest(t, lambda x: (x - np.sin(x)) / np.pi).pvalue > 1e-3
    for col in range(3):
        assert np.abs(R[:, :, col].mean(axis=0)).max() < 0.05
    # a random matrix is the view's R as it is: checked against the exact projection
    for r in R[:2]:
        img = fvr.render(spec, fvr.View.from_matrix(r), size=(24, 26))
        assert db(img, reference_projection(vol, r, (24, 26))) <= -45


# ---------------------------------------------------------------------------- bad pose files
@pytest.mark.parametrize(
    "name, content, msg",
    [
        ("nan.npy", np.array([[0.0, 0.0, np.nan]]), r"nan.npy\[0\].*finite"),
        ("shape.npy", np.zeros((4, 4)), r"shape \(N, 3\)"),
        ("shape3.npy", np.zeros((2, 3, 2)), r"\(N, 3, 3\)"),
        ("ndim.npy", np.zeros(3), "expected \\(N, 3\\) angles"),
        ("refl.npy", np.diag([1.0, -1.0, 1.0])[None], "reflection"),
        ("skew.npy", (np.eye(3) * 1.01)[None], "not orthonormal"),
        ("empty.npy", np.zeros((0, 3)), "no poses"),
        ("str.npy", np.array([["a", "b", "c"]]), "real numbers"),
        ("head.csv", "az,el,roll\n1,2,3\n", "header must be azimuth,elevation,roll"),
        ("nan.csv", "azimuth,elevation,roll\n1,2,3\n1,nan,3\n", "line 3.*finite"),
        ("fields.csv", "azimuth,elevation,roll\n1,2\n", "line 2.*3 numbers"),
        ("word.csv", "azimuth,elevation,roll\n1,two,3\n", "line 2.*not a number"),
        ("none.csv", "azimuth,elevation,roll\n", "no poses"),
        ("blank.csv", "", "empty pose file"),
        ("p.txt", "1,2,3", ".npy .*or .csv"),
    ],
)
def test_bad_pose_files(tmp_path, name, content, msg):
    p = tmp_path / name
    if isinstance(content, str):
        p.write_text(content)
    else:
        np.save(p, content)
    with pytest.raises(ValueError, match=msg):
        poses.load_poses(p)


def test_bad_pose_objects(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        poses.load_poses(tmp_path / "missing.npy")
    (tmp_path / "x.npy").write_bytes(b"not numpy")
    with pytest.raises(ValueError, match="readable"):
        poses.load_poses(tmp_path / "x.npy")
    with pytest.raises(TypeError):
        poses.as_matrices([fvr.View(), (1, 2, 3)])
    with pytest.raises(TypeError):
        poses.as_matrices(object())
    assert poses.as_matrices([(0, 0, 0), (90, 0, 0)]).shape == (2, 3, 3)
    assert poses.as_matrices(Rotation.identity()).shape == (1, 3, 3)
