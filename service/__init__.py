"""fvr-numba's HTTP service (FastAPI): ``service.app.create_app`` builds the application."""
