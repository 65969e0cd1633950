"""Display mapping (window, gamma, x-ray), encoders and the light vocabulary."""

import io
import math

import numpy as np
import pytest
from PIL import Image

from fvr_numba import imaging


def _ramp(h=16, w=64):
    return np.tile(np.linspace(0.0, 100.0, w, dtype=np.float32), (h, 1))


def test_window_maps_lo_to_0_and_hi_to_255():
    px, info = imaging.to_uint8(_ramp(), window=(0.0, 100.0))
    assert px.dtype == np.uint8 and px.shape == (16, 64)
    assert px[0, 0] == 0 and px[0, -1] == 255
    assert np.all(np.diff(px[0].astype(int)) >= 0)
    assert info["window"] == (0.0, 100.0)
    px2, _ = imaging.to_uint8(_ramp(), window="25,75")
    assert px2[0, :10].max() == 0 and px2[0, -10:].min() == 255


def test_auto_window_is_robust_to_outliers():
    a = _ramp()
    a[0, 0] = 1e9  # one hot pixel must not crush the rest to black
    px, info = imaging.to_uint8(a)
    lo, hi = info["window"]
    assert hi < 1e6
    assert px[8].mean() > 100


def test_gamma_invert_and_constant_image():
    a = _ramp()
    base, _ = imaging.to_uint8(a, window=(0, 100))
    bright, _ = imaging.to_uint8(a, window=(0, 100), gamma=2.2)
    assert bright[0, 32] > base[0, 32]
    inv, _ = imaging.to_uint8(a, window=(0, 100), invert=True)
    assert np.all(np.abs(inv.astype(int) + base.astype(int) - 255) <= 1)
    flat, _ = imaging.to_uint8(np.full((8, 8), 5.0, np.float32))
    assert flat.shape == (8, 8)


def test_xray_mode_is_transmission():
    a = _ramp()
    px, info = imaging.to_uint8(a, window=(0, 100), mode="xray")
    assert px[0, 0] == 255  # nothing in the way: the beam passes
    assert px[0, -1] == round(255 * imaging.XRAY_FLOOR)  # the window's top transmits 3 %
    assert info["k"] == pytest.approx(math.log(1 / imaging.XRAY_FLOOR) / 100)
    px_k, info_k = imaging.to_uint8(a, window=(0, 100), mode="xray", k=0.01)
    assert px_k[0, -1] == round(255 * math.exp(-1.0))


def test_rgb_keeps_channel_balance():
    a = np.stack([_ramp(), 0.5 * _ramp(), np.zeros_like(_ramp())], axis=-1)
    px, _ = imaging.to_uint8(a, window=(0, 100))
    assert px.shape == (16, 64, 3)
    assert abs(int(px[0, -1, 1]) - 128) <= 1 and px[0, -1, 2] == 0


def test_bad_arguments():
    with pytest.raises(ValueError):
        imaging.to_uint8(np.zeros((4, 4, 2)))
    with pytest.raises(ValueError):
        imaging.to_uint8(_ramp(), mode="mip")
    with pytest.raises(ValueError):
        imaging.to_uint8(_ramp(), gamma=0)
    for w in ("3,1", "a,b", "1", "nan,2", "1,inf"):
        with pytest.raises(ValueError):
            imaging.parse_window(w)
    assert imaging.parse_window("auto") == "auto" and imaging.parse_window(" 1, 2 ") == (1.0, 2.0)


@pytest.mark.parametrize("fmt, pil", [("png", "PNG"), ("webp", "WEBP"), ("jpg", "JPEG")])
@pytest.mark.parametrize("rgb", [False, True])
def test_render_image_encodes(fmt, pil, rgb):
    a = _ramp(32, 48)
    if rgb:
        a = np.stack([a, a[:, ::-1], 0.5 * a], axis=-1)
    data, media = imaging.render_image(a, fmt, window=(0, 100))
    assert media == imaging.MEDIA_TYPES[fmt]
    im = Image.open(io.BytesIO(data))
    assert im.format == pil and im.size == (48, 32)
    if fmt == "webp" and not rgb:  # WebP has no grey mode: it decodes as RGB with equal channels
        arr = np.asarray(im.convert("RGB")).astype(int)
        assert np.abs(arr[..., 0] - arr[..., 1]).max() <= 2
    else:
        assert im.mode == ("RGB" if rgb else "L")
    if fmt == "png":  # lossless: exactly the 8-bit pixels
        px, _ = imaging.to_uint8(a, window=(0, 100))
        assert np.array_equal(np.asarray(im), px)


def test_render_image_info():
    data, media, info = imaging.render_image(_ramp(), "png", return_info=True)
    lo, hi = info["window"]
    assert lo < hi


def test_parse_lights():
    lights = imaging.parse_lights("right:ff3333,top:33ff33")
    assert len(lights) == 2
    assert lights[0].direction == pytest.approx((1, 0, 0)) and lights[0].color == pytest.approx((1, 0.2, 0.2))
    assert lights[1].direction == pytest.approx((0, 1, 0))
    (l,) = imaging.parse_lights("top-left:#f00*2")
    assert l.direction == pytest.approx((-math.sqrt(0.5), math.sqrt(0.5), 0)) and l.color == pytest.approx((2, 0, 0))
    (l,) = imaging.parse_lights("1;2;2:red")
    assert l.direction == pytest.approx((1 / 3, 2 / 3, 2 / 3))
    (l,) = imaging.parse_lights("front")
    assert l.color == (1.0, 1.0, 1.0)
    assert imaging.parse_lights(None) == [] and imaging.parse_lights("") == []
    with pytest.raises(ValueError, match="at most 8"):
        imaging.parse_lights(",".join(["right"] * 9))
    for bad in ("right:zzzzzz", "right:12345", "sideways:ffffff", "left-right", "0;0;0", "right:ff0000*x", "nan;1;1"):
        with pytest.raises(ValueError):
            imaging.parse_lights(bad)


def test_gif():
    frames = [np.full((10, 12), i * 40, np.uint8) for i in range(5)]
    data = imaging.gif_bytes(frames)
    im = Image.open(io.BytesIO(data))
    assert im.format == "GIF" and im.n_frames == 5 and im.size == (12, 10)
    rgb = [np.zeros((10, 12, 3), np.uint8) + i for i in range(3)]
    assert Image.open(io.BytesIO(imaging.gif_bytes(rgb))).n_frames == 3


def test_auto_window_of_rgb_starts_at_zero():
    a = np.stack([_ramp() - 10.0] * 3, axis=-1)  # a little undershoot, as band-limited light has
    px, info = imaging.to_uint8(a)
    assert info["window"][0] == 0.0 and px[0, 0, 0] == 0


@pytest.mark.parametrize("shape", [(20, 30), (300, 300), (512, 512, 3), (12, 128, 128), (4, 200, 200, 3)])
def test_auto_window_matches_the_percentiles(shape):
    """The automatic window is numpy's 0.5 / 99.8 percentiles: exactly for images up to
    AUTO_SAMPLES pixels, within 2 % of the range on a regular subsample of larger ones (also
    for RGB images and for the film stacks of ``fvr turntable``)."""
    rng = np.random.default_rng(1)
    a = (
        rng.gamma(2.0, size=shape)
        + np.linspace(0, 3, shape[1] if len(shape) == 2 else shape[-2])[
            (...,) + ((None,) if len(shape) in (3, 4) and shape[-1] == 3 else ())
        ]
    ).astype(np.float32)
    lo, hi = imaging.auto_window(a)
    want = np.percentile(a, imaging.AUTO_PERCENTILES)
    if a.size <= imaging.AUTO_SAMPLES:
        assert np.allclose((lo, hi), want, rtol=1e-6, atol=1e-6)
    else:
        assert np.all(np.abs(np.array([lo, hi]) - want) <= 0.02 * (want[1] - want[0])), ((lo, hi), want)


@pytest.mark.parametrize("shape", [(1, 1), (7, 5), (64, 33), (5, 9, 3), (128, 96, 3)])
def test_png_writer_round_trips(shape):
    """The PNG writer's bytes decode (Pillow) to the same pixels, grey and RGB, any size, and
    are about as small as Pillow's own at the same zlib level."""
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    smooth = (127 + 100 * np.sin(xx / 7.0) * np.cos(yy / 5.0)).astype(np.uint8)
    px = smooth if len(shape) == 2 else np.stack([smooth, smooth[::-1], 255 - smooth], axis=2)
    px = px ^ (rng.random(shape) < 0.01).astype(np.uint8)  # a little noise
    data = imaging.encode(px, "png")
    back = np.asarray(Image.open(io.BytesIO(data)))
    assert back.dtype == np.uint8 and np.array_equal(back, px)
    bio = io.BytesIO()
    Image.fromarray(px).save(bio, format="PNG", compress_level=imaging.PNG_COMPRESS_LEVEL)
    assert len(data) <= 1.1 * len(bio.getvalue()) + 64
