"""Voxel models (render(model=...)): against exact line integrals of the interpolated object.

The oracle shares nothing with the renderer: along each pixel's ray the trilinear object is a
cubic polynomial in t within each cell of the voxel lattice (breaks where the ray crosses an
integer index plane), so 2-point Gauss-Legendre per segment is exact; the box-voxel object is
constant between half-integer planes, so the midpoint rule is exact (Siddon's sum)."""

from __future__ import annotations

import numpy as np
import pytest

import fvr_numba as fvr
from fvr_numba import voxel_model as vm
from fvr_numba.planning import plan_cost
from fvr_numba.testing.voxel_reference import exact_projection


def db(img, ref) -> float:
    return float(20 * np.log10(np.linalg.norm(img - ref) / np.linalg.norm(ref)))


def _phantom(shape, rough: bool = False, seed: int = 0):
    z, y, x = np.meshgrid(*[np.arange(n) - (n - 1) / 2 for n in shape], indexing="ij")
    v = np.exp(-(x**2 / 14 + y**2 / 9 + z**2 / 11)) + 0.4 * np.exp(-((x - 2) ** 2 + (y + 1) ** 2 + z**2) / 3)
    if rough:  # a box cut with sharp faces and voxel noise: content up to the band's edge
        v = v + ((abs(x) < 3) & (abs(y) < 2.5) & (abs(z) < 3.5)) + 0.3 * np.random.default_rng(seed).random(shape)
    return v.astype(np.float32)


VIEWS = [fvr.View(0, 0, 0), fvr.View(90, 0, 0), fvr.View(37, 23, 11), fvr.View(-61, 48, 130)]
CENTER = (0.13, -0.07)  # no ray on a voxel face (where the box object is ambiguous)


@pytest.mark.parametrize(
    "shape,spacing,p",
    [((11, 13, 16), (1.0, 1.0, 1.0), 1.0), ((10, 12, 9), (2.0, 1.0, 1.5), 1.0), ((12, 12, 12), (1.0, 1.0, 1.0), 0.7)],
)
def test_trilinear_and_voxel_match_the_exact_projection(shape, spacing, p):
    """Axis and oblique views, odd/even and non-cubic sizes, anisotropic voxels, a magnified
    view: the trilinear model within -45 dB of the exact trilinear projection, the voxel model
    within -30 dB of Siddon's, on a smooth phantom and on a rough one (a cut box plus noise);
    the band-limited image is much farther from either (the models change the image)."""
    for rough in (False, True):
        vol = _phantom(shape, rough)
        spec = fvr.prepare(vol, quality="balanced", spacing=spacing)
        for view in VIEWS:
            R = view.matrix
            size = (23, 26)
            tri = exact_projection(vol, R, size, p, spacing, "trilinear", CENTER)
            box = exact_projection(vol, R, size, p, spacing, "voxel", CENTER)
            got = {m: fvr.render(spec, view, size, pixel_size=p, center=CENTER, model=m) for m in vm.MODELS}
            assert db(got["trilinear"], tri) <= -45.0, (rough, view)
            assert db(got["voxel"], box) <= -30.0, (rough, view)
            if rough:
                assert db(got["bandlimited"], tri) > db(got["trilinear"], tri) + 15.0


def test_a_window_of_a_large_image_and_a_pan():
    """An image larger than the footprint (the grid is a window of it: oy, ox > 0) at `fast`."""
    vol = _phantom((10, 11, 12), rough=True)
    spec = fvr.prepare(vol, quality="fast")
    view = fvr.View(33, -21, 14)
    r = fvr.Renderer(spec, (64, 70), center=(3.1, -2.2), model="trilinear")
    plan = r.plan(view)
    assert plan.oy > 0 and plan.ox > 0
    ref = exact_projection(vol, view.matrix, (64, 70), 1.0, model="trilinear", center=(3.1, -2.2))
    assert db(r(view), ref) <= -30.0


def test_default_is_the_bandlimited_image_bit_for_bit():
    vol = _phantom((10, 11, 12), rough=True)
    spec = fvr.prepare(vol)
    for view in VIEWS[:3]:
        a = fvr.render(spec, view, 24)
        b = fvr.render(spec, view, 24, model="bandlimited")
        assert np.array_equal(a, b)
        assert not np.array_equal(a, fvr.render(spec, view, 24, model="trilinear"))


def test_drr_uses_the_model():
    hu = (_phantom((10, 12, 11), rough=True) * 1500.0 - 1000.0).astype(np.float32)
    spec = fvr.prepare(hu, units="hu")
    view = fvr.View(30, 10, 0)
    for model in ("trilinear", "voxel"):
        lines = fvr.render(spec, view, 20, model=model)
        I = fvr.render(spec, view, 20, model=model, drr=True, mu_water=0.02)
        assert np.allclose(I, np.exp(-0.02 * np.maximum(lines, 0) / 1000), rtol=1e-5, atol=1e-7)
        assert not np.allclose(I, fvr.render(spec, view, 20, drr=True, mu_water=0.02), rtol=1e-4, atol=0)


def test_more_translates_lower_error():
    """The truncation: a smaller eps keeps more translates and the error falls (rough content)."""
    vol = _phantom((11, 12, 13), rough=True, seed=3)
    spec = fvr.prepare(vol)
    view = fvr.View(0, 0, 0)
    ref = exact_projection(vol, view.matrix, (24, 24), 1.0, model="voxel", center=CENTER)
    errs, counts = [], []
    old = dict(vm.EPS)
    try:
        for eps in (0.2, 0.06, 0.01):
            vm.EPS["voxel"] = eps
            r = fvr.Renderer(spec, 24, model="voxel", center=CENTER)
            counts.append(len(r.plan(view).blocks))
            errs.append(db(r(view), ref))
    finally:
        vm.EPS.update(old)
    assert counts[0] < counts[1] < counts[2]
    assert errs[0] > errs[1] + 3 and errs[1] > errs[2] + 3
    t = [vm.truncation("voxel", e) for e in (0.2, 0.06, 0.01)]
    assert t[0]["K"] < t[1]["K"] < t[2]["K"] and t[0]["edge_db"] > t[1]["edge_db"] > t[2]["edge_db"]


def test_cost_includes_the_extra_samples():
    """plan_cost counts every block's samples: the predicted samples are those the kernel
    visits (the render's counts never exceed them), and bytes and seconds grow with the model
    (against the band-limited view on the same grid: a model's tail is at most MODEL_TAIL)."""
    from fvr_numba.planning import MODEL_TAIL
    from fvr_numba.testing.worst_views import one_tail

    spec = fvr.prepare(_phantom((12, 13, 14), rough=True))
    view = fvr.View(25, 15, 5)
    base = fvr.Renderer(one_tail(spec, min(spec.encoding.tail, MODEL_TAIL)), 32).cost(view)
    for model in ("trilinear", "voxel"):
        r = fvr.Renderer(spec, 32, model=model)
        plan = r.plan(view)
        c = r.cost(view)
        assert c == plan_cost(plan, spec)
        assert c.slice[0] == vm.block_samples(plan.blocks) > base.slice[0] * base.slice[1]
        assert c.seconds > base.seconds and c.nbytes > base.nbytes
        _, st = r.render_with_stats(view)
        assert 0 < (st["large_samples"] + st["small_samples"]) // 2 <= c.slice[0]
    assert len(fvr.Renderer(spec, 32, model="voxel").plan(view).blocks) > len(
        fvr.Renderer(spec, 32, model="trilinear").plan(view).blocks
    )


def test_a_model_view_takes_at_most_the_model_tail():
    """A model's projection ends a voxel past the samples: its view takes at most
    planning.MODEL_TAIL, whatever the band-limited views of the spectrum take (here 8): the same
    plan and image as the spectrum with that tail."""
    from fvr_numba.planning import MODEL_TAIL
    from fvr_numba.testing.worst_views import one_tail

    spec = fvr.prepare(_phantom((12, 13, 14), rough=True))
    assert spec.encoding.tail > MODEL_TAIL
    low = one_tail(spec, MODEL_TAIL)
    view = fvr.View(25, 15, 5)

    def grid(renderer):
        plan = renderer.plan(view)
        return plan.Ly, plan.Lx

    full = grid(fvr.Renderer(spec, 32))
    for model in ("trilinear", "voxel"):
        r, q = fvr.Renderer(spec, 32, model=model), fvr.Renderer(low, 32, model=model)
        assert grid(r) == grid(q) < full
        assert r.cost(view) == q.cost(view) and np.array_equal(r(view), q(view))


def test_bad_model_and_refused_options():
    spec = fvr.prepare(_phantom((8, 9, 10)), shading=True)
    with pytest.raises(ValueError, match="model"):
        fvr.render(spec, fvr.View(), 16, model="cubic")
    with pytest.raises(TypeError, match="model"):
        fvr.render(spec, fvr.View(), 16, model=2)
    for extra in (
        {"depth_cue": 0.5},
        {"ambient": 0.3},
        {"lights": [fvr.Light((0, 0, -1))]},
    ):
        with pytest.raises(ValueError, match="model"):
            fvr.Renderer(spec, 16, model="trilinear", **extra)


def test_clip_and_preview_with_a_model():
    vol = _phantom((10, 11, 12), rough=True)
    spec = fvr.prepare(vol)
    view = fvr.View(20, 30, 0)
    img = fvr.render(spec, view, 24, model="trilinear", clip=True)
    assert np.array_equal(img == 0, ~fvr.footprint_mask(spec, view, 24) | (img == 0))
    small = fvr.render(spec, view, 24, model="trilinear", preview=True)
    ref = exact_projection(vol, view.matrix, small.shape, 2.0, model="trilinear")
    assert db(small, ref) <= -40.0


def test_service_params_model():
    from fastapi import HTTPException

    from fvr_numba.service.params import ViewParams

    spec = fvr.prepare(_phantom((8, 9, 10)))
    a, b = ViewParams(), ViewParams(model="trilinear")
    assert a.key != b.key and ViewParams(model="bandlimited").key == a.key
    assert b.renderer(spec).model == "trilinear"
    with pytest.raises(HTTPException) as exc:
        ViewParams(model="trilinear", lights="right:ff0000").renderer(fvr.prepare(_phantom((8, 9, 10)), shading=True))
    assert exc.value.status_code == 422 and "model" in exc.value.detail


def test_cli_model(tmp_path):
    from fvr_numba import cli

    out = tmp_path / "t.npy"
    assert cli.main(["render", "demo", "--model", "voxel", "--size", "48", "-o", str(out)]) == 0
    img = np.load(out)
    assert cli.main(["render", "demo", "--size", "48", "-o", str(tmp_path / "b.npy")]) == 0
    assert img.shape == (48, 48) and not np.array_equal(img, np.load(tmp_path / "b.npy"))


def test_predicted_bytes_bound_the_allocations():
    """Renderer.cost(view).nbytes of a model's view bounds what rendering it allocates (numpy's
    arrays, traced), the plan included: the service admits it by that number."""
    import tracemalloc

    spec = fvr.prepare(_phantom((20, 22, 24), rough=True))
    for model in ("trilinear", "voxel"):
        for view in (fvr.View(0, 0, 0), fvr.View(30, 20, 10)):
            r = fvr.Renderer(spec, 64, model=model)
            r(view)
            tracemalloc.start()
            try:
                r(view)
                peak = tracemalloc.get_traced_memory()[1]
            finally:
                tracemalloc.stop()
            nbytes = r.cost(view).nbytes
            assert 0.5 * nbytes < peak <= nbytes, (model, view, peak, nbytes)
