"""Batches of view poses: pose files and generators, all as float64 (N, 3, 3) rotation stacks.

A pose is the view's rotation R (columns U, W, V in world x, y, z; see :mod:`fvr_numba.view`):
``U = R[:, 0]`` runs along image columns, ``W = R[:, 1]`` along rows (top to bottom),
``V = R[:, 2]`` is the viewing direction.  Every function here returns such stacks, which
:func:`to_views` (or ``View.from_matrix``) turns into views; angles are the README's
``R = Ry(azimuth) Rx(elevation) Rz(roll)``, in degrees.

Pose files (:func:`load_poses`, :func:`save_poses`):

* ``.npy`` of shape (N, 3): one (azimuth, elevation, roll) row of degrees per pose;
* ``.npy`` of shape (N, 3, 3): one rotation matrix per pose (a single pose is (1, 3, 3): a
  two-dimensional array is always read as angles);
* ``.csv``: a header line ``azimuth,elevation,roll`` then one row of degrees per pose (blank
  lines and lines starting with ``#`` are skipped).

Everything is checked before any work: NaN or Inf, a wrong shape, an empty file, or a matrix
that is not a proper rotation (``R^T R = I`` and ``det R = +1`` within 1e-6) is a
``ValueError`` naming the first bad pose.
"""

from __future__ import annotations

import csv
import io as _io
import math
from pathlib import Path

import numpy as np

from .view import View, angles_to_matrices, check_angles, check_rotations, matrices_to_angles

CSV_HEADER = ("azimuth", "elevation", "roll")
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def as_matrices(poses, name: str = "poses") -> np.ndarray:
    """Anything that names a batch of poses -> a checked float64 (N, 3, 3) stack.

    Accepts a pose file path (str or Path, see :func:`load_poses`), an (N, 3) array of angles,
    an (N, 3, 3) array of matrices, a :class:`~fvr_numba.View` or a list of them, a list of
    (azimuth, elevation, roll) triples, or a ``scipy.spatial.transform.Rotation``.
    """
    if isinstance(poses, (str, Path)):
        return load_poses(poses)
    if isinstance(poses, View):
        return check_rotations(poses.matrix[None], name)
    try:
        from scipy.spatial.transform import Rotation

        if isinstance(poses, Rotation):
            m = poses.as_matrix()
            return check_rotations(m[None] if m.ndim == 2 else m, name)
    except ImportError:  # pragma: no cover - scipy is a dependency
        pass
    if isinstance(poses, (list, tuple)) and poses and all(isinstance(v, View) for v in poses):
        return check_rotations(np.stack([v.matrix for v in poses]), name)
    if isinstance(poses, (list, tuple)) and any(isinstance(v, View) for v in poses):
        raise TypeError(f"{name}: a list of poses must hold only fvr_numba.View objects or only angle triples")
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(
            f"{name}: expected a pose file, (N, 3) angles, (N, 3, 3) matrices, Views or a "
            f"scipy Rotation, got {type(poses).__name__}"
        ) from None
    return _from_array(arr, name)


def _from_array(arr: np.ndarray, name: str) -> np.ndarray:
    if arr.ndim == 2:
        return angles_to_matrices(check_angles(arr, name))
    if arr.ndim == 3:
        return check_rotations(arr, name)
    raise ValueError(f"{name}: expected (N, 3) angles in degrees or (N, 3, 3) rotation matrices, got shape {arr.shape}")


def load_poses(path) -> np.ndarray:
    """Read a pose file (``.npy`` angles or matrices, or ``.csv`` angles; see the module
    docstring) -> a checked float64 (N, 3, 3) stack."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"poses: no such file: {p}")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise ValueError(f"{p.name}: not a readable .npy pose file ({exc})") from None
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"{p.name}: poses must be real numbers, got dtype {arr.dtype}")
        return _from_array(arr.astype(np.float64), p.name)
    if suffix == ".csv":
        return angles_to_matrices(_read_csv(p))
    raise ValueError(
        f"{p.name}: a pose file is .npy ((N, 3) degrees or (N, 3, 3) matrices) or .csv "
        f"(header {','.join(CSV_HEADER)}), got {suffix or 'no suffix'}"
    )


def _read_csv(p: Path) -> np.ndarray:
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p.name}: unreadable pose file ({exc})") from None
    rows = []
    header = None
    for lineno, row in enumerate(csv.reader(_io.StringIO(text)), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        cells = [c.strip() for c in row]
        if header is None:
            header = tuple(c.lower() for c in cells)
            if header != CSV_HEADER:
                raise ValueError(
                    f"{p.name} line {lineno}: the header must be {','.join(CSV_HEADER)}, got {','.join(cells)}"
                )
            continue
        if len(cells) != 3:
            raise ValueError(
                f"{p.name} line {lineno}: expected 3 numbers (azimuth,elevation,roll), got {len(cells)} fields"
            )
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            raise ValueError(f"{p.name} line {lineno}: not a number in {','.join(cells)}") from None
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"{p.name} line {lineno}: angles must be finite, got {','.join(cells)}")
        rows.append(vals)
    if header is None:
        raise ValueError(f"{p.name}: empty pose file (expected the header {','.join(CSV_HEADER)})")
    if not rows:
        raise ValueError(f"{p.name}: no poses after the header")
    return check_angles(np.array(rows), p.name)


def save_poses(path, poses) -> Path:
    """Write poses (anything :func:`as_matrices` takes) to ``path``: ``.npy`` holds the (N, 3, 3)
    matrices exactly; ``.csv`` the (azimuth, elevation, roll) degrees that ``View.from_matrix``
    recovers, to 17 significant digits (round trip to ~1e-15)."""
    p = Path(path)
    R = as_matrices(poses)
    suffix = p.suffix.lower()
    if suffix == ".npy":
        np.save(p, R)
    elif suffix == ".csv":
        a = matrices_to_angles(R)
        lines = [",".join(CSV_HEADER)] + [",".join(f"{v:.17g}" for v in row) for row in a]
        p.write_text("\n".join(lines) + "\n")
    else:
        raise ValueError(f"{p.name}: save poses as .npy or .csv, got {suffix or 'no suffix'}")
    return p


def to_views(poses) -> list[View]:
    """Poses (anything :func:`as_matrices` takes) as a list of Views carrying the exact matrices."""
    return [View._from_checked(r) for r in as_matrices(poses)]


def to_angles(poses) -> np.ndarray:
    """Poses as (N, 3) degrees (azimuth, elevation, roll), as ``View.from_matrix`` recovers them."""
    return matrices_to_angles(as_matrices(poses))


# ---------------------------------------------------------------------------- generators
def _count(n, name="n") -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {n!r}")
    if n < 1:
        raise ValueError(f"{name} must be >= 1, got {n}")
    return int(n)


def _finite(name, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number of degrees, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    return v


def _axis_rotation(axis, theta) -> np.ndarray:
    """Rotations by angles theta (radians, (N,)) about the unit vector ``axis``: (N, 3, 3)."""
    k = np.asarray(axis, dtype=np.float64)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    c, s = np.cos(theta)[:, None, None], np.sin(theta)[:, None, None]
    return np.eye(3) * c + s * K + (1.0 - c) * np.outer(k, k)


def _unit_axis(axis) -> np.ndarray:
    if isinstance(axis, str):
        if axis.lower() not in _AXES:
            raise ValueError(f"axis must be 'x', 'y', 'z' or a 3-vector, got {axis!r}")
        return np.array(_AXES[axis.lower()])
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all() or not a.any():
        raise ValueError(f"axis must be 'x', 'y', 'z' or a non-zero finite 3-vector, got {axis!r}")
    return a / np.linalg.norm(a)


def orbit(
    n: int, elevation: float = 0.0, axis="y", *, roll: float = 0.0, start: float = 0.0, turn: float = 360.0
) -> np.ndarray:
    """n poses turning about a world axis in equal steps: a turntable / C-arm orbit.

    With ``axis="y"`` (default) pose k is ``View(start + k turn / n, elevation, roll)``:
    the viewing direction circles the world y axis (numpy axis 1) at ``elevation`` degrees out of
    the x-z plane; pose 0 looks down +z (``volume.sum(axis=0)`` at elevation 0), the pose a
    quarter turn later (azimuth 90) down +x (``volume.sum(axis=2)``).  For another axis
    (``"x"``, ``"z"`` or any 3-vector a) the same orbit is carried by the rotation that takes
    world y to a along the shortest arc (about y x a), so the view direction circles a.
    ``turn`` is the arc covered, excluded at its end (a full turn repeats no frame).
    """
    n = _count(n)
    el, rl, a0, arc = (
        _finite(k, v) for k, v in (("elevation", elevation), ("roll", roll), ("start", start), ("turn", turn))
    )
    az = a0 + arc * np.arange(n) / n
    R = angles_to_matrices(np.stack([az, np.full(n, el), np.full(n, rl)], axis=1))
    a = _unit_axis(axis)
    y = np.array([0.0, 1.0, 0.0])
    c = float(a @ y)
    if c > 1.0 - 1e-15:
        return R
    if c < -1.0 + 1e-15:  # the axis is -y: a half turn about z takes y to -y
        Q = np.diag([-1.0, -1.0, 1.0])
    else:
        k = np.cross(y, a)
        Q = _axis_rotation(k / np.linalg.norm(k), np.array([math.acos(c)]))[0]
    return check_rotations(Q @ R)


def random_rotations(n: int, seed=None) -> np.ndarray:
    """n rotations drawn uniformly from SO(3) (the Haar measure): unit quaternions from
    normalised 4D Gaussians (``numpy.random.default_rng(seed)``), as (n, 3, 3) matrices."""
    n = _count(n)
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.empty((n, 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return check_rotations(R)


def from_directions(directions, roll: float = 0.0) -> np.ndarray:
    """Poses looking along the given directions (world x, y, z; (3,) or (N, 3), any length):
    V = d / |d|, with azimuth = atan2(d_x, d_z), elevation = asin(-d_y) and the given roll, so
    that with roll 0 the image's columns U stay in the world x-z plane.  Looking along +x gives
    ``volume.sum(axis=2)``, along +y (elevation -90) ``volume.sum(axis=1)``, along +z
    ``volume.sum(axis=0)``."""
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim == 1:
        d = d[None]
    if d.ndim != 2 or d.shape[1] != 3 or d.shape[0] == 0:
        raise ValueError(f"directions must have shape (3,) or (N, 3), got {np.shape(directions)}")
    if not np.isfinite(d).all():
        raise ValueError("directions must be finite")
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm == 0):
        raise ValueError(f"directions[{int(np.argmax(norm == 0))}] is the zero vector")
    d = d / norm[:, None]
    el = np.degrees(np.arcsin(np.clip(-d[:, 1], -1.0, 1.0)))
    az = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    return angles_to_matrices(np.stack([az, el, np.full(len(d), _finite("roll", roll))], axis=1))


def fibonacci_directions(n: int) -> np.ndarray:
    """n nearly evenly spread unit vectors (the Fibonacci / golden-angle lattice), poles on the
    world y axis: d_y = 1 - (2k + 1)/n, longitude k * pi (3 - sqrt 5).  (n, 3)."""
    n = _count(n)
    k = np.arange(n, dtype=np.float64)
    y = 1.0 - (2.0 * k + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - y * y))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.sin(phi), y, r * np.cos(phi)], axis=1)


def fibonacci_sphere(n: int, roll: float = 0.0) -> np.ndarray:
    """n poses whose viewing directions V are :func:`fibonacci_directions` (n) -- an even
    covering of the sphere of directions, e.g. for a DRR library -- each with the frame of
    :func:`from_directions` (image columns in the world x-z plane at roll 0)."""
    return from_directions(fibonacci_directions(n), roll)
