"""The HTTP control and metrics API (FastAPI): ``create_app`` in :mod:`fmguard.api.main`."""
