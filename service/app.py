"""The app factory. ``create_app(settings)`` builds one FastAPI app over one database; tests build their own.

Reads go through the store's reader engine (a pool as large as the endpoint thread pool, short transactions,
keyset paging), so a dashboard never holds a snapshot that pins the SQLite WAL or blocks the workers.
The state-changing routes are mounted only when the settings carry a token.
"""

from __future__ import annotations

import logging
import uuid
from contextlib import asynccontextmanager
from importlib import resources

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DBAPIError, OperationalError

from hydra_db import __version__
from hydra_db.errors import HydraInputError

from .deps import PotentialCache, TTLCache, open_database
from .routes import actions, graph, health, kinetics, landscape, minima, paths, runs, saddles
from .settings import ServiceSettings
from .status_cache import StatusCache

log = logging.getLogger("hydra_db.service")


def create_app(settings: ServiceSettings, *, database=None) -> FastAPI:
    """Build the service. ``database``: an open ``hydra_db.store.db.Database`` to use instead of opening
    ``settings.db_url`` (the caller then owns it)."""
    if not isinstance(settings, ServiceSettings):
        raise HydraInputError(f"settings must be a ServiceSettings, got {type(settings).__name__}")
    db = database if database is not None else open_database(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # Sync endpoints run on anyio's thread pool; make it exactly as large as the read pool (the status
        # refresher's one extra connection comes out of the pool's overflow).
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.threads
        try:
            yield
        finally:
            app.state.status.close()
            if database is None:
                db.dispose()

    app = FastAPI(
        title=settings.title,
        version=__version__,
        summary="Minima, saddles and minimum-energy paths of a Hydra String Method exploration",
        lifespan=lifespan,
        docs_url=None,  # served below from vendored files: nothing is fetched from a CDN
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.potentials = PotentialCache()
    app.state.status = StatusCache(db, settings)
    app.state.views = TTLCache(settings.view_cache_s)
    app.state.kinetics = kinetics.KineticsCache()

    _install_error_handlers(app)

    for module in (health, runs, minima, saddles, paths, graph, kinetics, landscape):
        app.include_router(module.router)
    if settings.writable:
        app.include_router(actions.router)

    static_dir = resources.files(__package__) / "static"
    app.mount("/static", StaticFiles(directory=str(static_dir)), name="static")

    @app.get("/", include_in_schema=False)
    def dashboard() -> FileResponse:
        return FileResponse(str(static_dir / "index.html"), media_type="text/html")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="openapi.json", title=f"{settings.title} API",
                                   swagger_js_url="static/swagger-ui/swagger-ui-bundle.js",
                                   swagger_css_url="static/swagger-ui/swagger-ui.css",
                                   swagger_favicon_url="static/swagger-ui/favicon-32x32.png")

    return app


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(HydraInputError)
    async def _input_error(request: Request, exc: HydraInputError) -> JSONResponse:
        # the library's own validation (systems, HSM parameters): same shape as FastAPI's 422
        return JSONResponse(status_code=422, content={"detail": [{"loc": ["body"], "msg": str(exc), "type": "value_error"}]})

    @app.exception_handler(OperationalError)
    async def _db_busy(request: Request, exc: OperationalError) -> JSONResponse:
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, exc.orig)
        return JSONResponse(status_code=503, content={"detail": "the database is busy or unreachable; retry"},
                            headers={"Retry-After": "1"})

    @app.exception_handler(DBAPIError)
    async def _db_error(request: Request, exc: DBAPIError) -> JSONResponse:
        ref = uuid.uuid4().hex[:12]
        log.error("database error %s on %s %s", ref, request.method, request.url.path, exc_info=exc)
        return JSONResponse(status_code=503, content={"detail": f"database error (logged as {ref}); retry"})

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # The last line of defence: inputs are validated so this should never run; if it does, the
        # client gets a clean message and the log gets the traceback under the same reference.
        ref = uuid.uuid4().hex[:12]
        log.error("unhandled error %s on %s %s", ref, request.method, request.url.path, exc_info=exc)
        return JSONResponse(status_code=500, content={"detail": f"internal error (logged as {ref})"})
