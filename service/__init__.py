"""fvr-numba's HTTP service (FastAPI), installed as ``fvr_numba.service`` (the repository keeps it
in its top-level ``service/`` folder): ``fvr_numba.service.app.create_app`` builds the application."""
