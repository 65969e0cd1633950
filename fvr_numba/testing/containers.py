"""One chiral object stored several ways (for the orientation tests): whatever the container,
the readers must give the same (z, y, x) volume in LPS, so the same letters and pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def chiral_object():
    """A chiral object in LPS voxel order (z, y, x): a body, a block at the patient's Left
    (high x), a rod towards the Head (high z), a bump at the back (Posterior, high y)."""
    nz, ny, nx = 20, 22, 24
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (nz, ny, nx)], indexing="ij")
    v = ((x / 0.55) ** 2 + (y / 0.5) ** 2 + (z / 0.6) ** 2 < 1) * 100.0
    v += ((x > 0.65) & (x < 0.9) & (np.abs(y) < 0.3) & (np.abs(z) < 0.3)) * 400.0  # Left
    v += ((z > 0.6) & (z < 0.95) & (np.abs(x) < 0.15) & (np.abs(y) < 0.15)) * 300.0  # Head
    v += ((y > 0.55) & (y < 0.85) & (np.abs(x) < 0.2) & (np.abs(z + 0.3) < 0.2)) * 200.0  # Posterior
    return v.astype(np.int16)


def three_containers(folder):
    """The object as an axial DICOM series, a sagittal DICOM series and a radiological NIfTI
    (LAS storage, negative determinant), written into ``folder``; needs pydicom and nibabel.

    Returns
    -------
    (volume, spacing (dz, dy, dx), {"axial": path, "sagittal": path, "nifti": path})
    """
    import nibabel as nib

    from .dicom import dicom_slice, zip_series

    tmp_path = Path(folder)
    v = chiral_object()
    nz, ny, nx = v.shape
    sx, sy, sz = 0.9, 1.0, 1.2
    out = {}
    axial = [
        (
            f"a/{k}.dcm",
            dicom_slice(
                k, shape=v[k].shape, iop=(1, 0, 0, 0, 1, 0), dz=sz, pixel_spacing=(sy, sx), pixels=v[k], intercept=0.0
            ),
        )
        for k in range(nz)
    ]
    # rows along +y (posterior), columns along -z (feet): the slice normal is -x
    sagittal = [
        (
            f"s/{k}.dcm",
            dicom_slice(
                k,
                shape=(nz, ny),
                iop=(0, 1, 0, 0, 0, -1),
                dz=sx,
                pixel_spacing=(sz, sy),
                pixels=v[::-1, :, nx - 1 - k],
                intercept=0.0,
            ),
        )
        for k in range(nx)
    ]
    for name, members in (("axial", axial), ("sagittal", sagittal)):
        p = tmp_path / f"{name}.zip"
        p.write_bytes(zip_series(members))
        out[name] = p
    # radiological NIfTI: i runs to the patient's left (-R in NIfTI's RAS world), j anterior, k up
    xyz = v.transpose(2, 1, 0)[:, ::-1, :]
    A = np.diag([-sx, sy, sz, 1.0])
    nib.save(nib.Nifti1Image(np.ascontiguousarray(xyz), A), tmp_path / "radiological.nii")
    assert np.linalg.det(A[:3, :3]) < 0
    out["nifti"] = tmp_path / "radiological.nii"
    return v, (sz, sy, sx), out
