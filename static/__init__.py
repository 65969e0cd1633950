"""The rotate page (index.html, app.js, transfer.js, style.css, favicon.svg), installed as the package data of
``fvr_numba.service.static``.

This file only makes the folder an importable package, so that ``importlib.resources`` finds
the page in an editable install (the source tree) and a regular one (site-packages) alike; the
service never serves it (nor its byte code).
"""
