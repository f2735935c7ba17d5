"""hydra-db HTTP service: a read API over an exploration database, and a live dashboard.

``create_app(ServiceSettings(db_url=...))`` builds the FastAPI app; ``hydra-db serve`` runs it under uvicorn.
"""

from .app import create_app
from .settings import ServiceSettings

__all__ = ["create_app", "ServiceSettings"]
