"""The query and path parameters of the API, with their bounds (FastAPI answers 422 outside them).

The text values (lights, window, centre) are parsed by :mod:`fvr_numba.parsing`, as on the
command line; the service adds its own limits (:data:`MAX_SIDE`, the pixel-size range, the pan).
"""
from __future__ import annotations

import math
from typing import Annotated, Literal

from fastapi import HTTPException, Path as PathParam, Query

import fvr_numba as fvr
from fvr_numba import parsing

from .store import ID_PATTERN

#: Largest image side (pixels) a view may ask for.
MAX_SIDE = 2048

VolumeId = Annotated[str, PathParam(pattern=ID_PATTERN, description="24 hex digits")]
Angle = Annotated[float, Query(ge=-3600.0, le=3600.0, allow_inf_nan=False, description="degrees")]
Side = Annotated[int | None, Query(ge=8, le=MAX_SIDE, description="pixels")]


class ViewParams:
    """Query parameters of a view; FastAPI answers 422 for anything out of bounds."""

    def __init__(
        self,
        azimuth: Angle = 0.0,
        elevation: Angle = 0.0,
        roll: Angle = 0.0,
        size: Annotated[int | None, Query(
            ge=8, le=MAX_SIDE, description="square image side in pixels; the volume's diagonal fits it")] = None,
        width: Side = None,
        height: Side = None,
        zoom: Annotated[float, Query(
            ge=0.05, le=50.0, allow_inf_nan=False,
            description="magnification on top of the fit (ignored when pixel_size is given)")] = 1.0,
        pixel_size: Annotated[float | None, Query(
            gt=0.0, le=1e9, allow_inf_nan=False,
            description="mm per output pixel (the volume's spacing units); overrides the fit and zoom; "
                        "within 1/100 .. 1000 times the smallest voxel spacing")] = None,
        center: Annotated[str | None, Query(
            max_length=64,
            description="cu,cv: pan the image window, in mm in the image plane (u right, v down); "
                        "within 10 volume diagonals")] = None,
        depth_cue: Annotated[float, Query(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0,
        depth_cue_mode: Literal["linear", "sine"] = "linear",
        ambient: Annotated[float | None, Query(
            ge=0.0, le=100.0, allow_inf_nan=False, description="ambient term; gives RGB")] = None,
        lights: Annotated[str | None, Query(
            max_length=512, description="e.g. right:ff3333,top:33ff33 (at most 8)")] = None,
        preview: bool = False,
        window: Annotated[str, Query(
            max_length=80, description="'auto' or 'lo,hi' in line-integral units")] = "auto",
        gamma: Annotated[float, Query(ge=0.05, le=20.0, allow_inf_nan=False)] = 1.0,
        invert: bool = False,
        clip: Annotated[bool, Query(
            description="zero the pixels outside the volume's outline (where the band-limited image has only "
                        "ringing from content cut by the volume's faces)")] = False,
        mode: Literal["line", "xray"] = "line",
        k: Annotated[float | None, Query(
            gt=0.0, le=1e6, allow_inf_nan=False, description="x-ray attenuation; default from the window")] = None,
        quality: Annotated[int | None, Query(ge=1, le=100, description="JPEG/WebP quality")] = None,
    ):
        try:
            self.window = parsing.parse_window(window)
            self.lights = parsing.parse_lights(lights)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        self.view = fvr.View(azimuth, elevation, roll)
        try:
            self.center = parsing.parse_center(center)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        self.pixel_size = pixel_size
        self.size, self.width, self.height, self.zoom = size, width, height, zoom
        self.depth_cue, self.depth_cue_mode, self.ambient = depth_cue, depth_cue_mode, ambient
        self.preview = preview
        self.gamma, self.invert, self.mode, self.k, self.quality = gamma, invert, mode, k, quality
        self.clip = bool(clip)
        self.key = (
            float(azimuth), float(elevation), float(roll), size, width, height, float(zoom),
            None if pixel_size is None else float(pixel_size), self.center,
            float(depth_cue), depth_cue_mode, ambient, tuple((li.direction, li.color) for li in self.lights),
            bool(preview), self.window, float(gamma), bool(invert), mode, k, quality, bool(clip),
        )

    def geometry(self, shape, spacing=(1.0, 1.0, 1.0)):
        """(size, pixel_size, center) for a volume.

        The image size is ``size`` (or ``width``/``height``), else the core's default: the
        volume's physical diagonal at one pixel per smallest voxel spacing.  The pixel size is
        ``pixel_size`` when given (mm per pixel, zoom is then ignored), else the fit: the
        diagonal spans the smaller side, divided by ``zoom`` (:func:`fvr_numba.parsing.fit_geometry`).
        Out-of-range values for this volume raise HTTPException(422)."""
        try:
            size, pixel = parsing.fit_geometry(shape, spacing, size=self.size, width=self.width,
                                               height=self.height, zoom=self.zoom, pixel_size=self.pixel_size)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        p0 = min(spacing)
        if self.pixel_size is not None and not (p0 / 100.0 <= pixel <= 1000.0 * p0):
            raise HTTPException(422, f"pixel_size: {pixel:g} mm is out of range for this volume "
                                     f"({p0 / 100:.4g} .. {1000 * p0:.4g} mm: 1/100 .. 1000 times its "
                                     "smallest spacing)")
        diag = math.sqrt(sum((n * s) ** 2 for n, s in zip(shape, spacing)))
        if any(abs(c) > 10.0 * diag for c in self.center):
            raise HTTPException(422, f"center: ({self.center[0]:g}, {self.center[1]:g}) mm is more than 10 volume "
                                     f"diagonals ({10 * diag:.4g} mm) from the volume's centre")
        return size, pixel, self.center
