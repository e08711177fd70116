"""The browser console, served by the app: static files from ``web/public`` at ``/console/``,
uPlot from ``web/node_modules`` (installed from the lock file by ``make install``) at
``/console/vendor/uplot/``, the console's own API (``app.api.console``) under
``/api/console``, and ``/`` redirecting to the console.

``mount_console(app)`` is called once by ``app.server.create_app``; the 3D view it may start
(viser, its own port) is stopped when the app shuts down.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from app.api import API_PREFIX
from app.api import console as console_api

logger = logging.getLogger(__name__)

WEB = Path(__file__).resolve().parents[1] / "web"
PUBLIC = WEB / "public"
UPLOT_DIST = WEB / "node_modules" / "uplot" / "dist"
CONSOLE_PATH = "/console"


def mount_console(app: FastAPI, public: Path = PUBLIC, uplot_dist: Path = UPLOT_DIST) -> None:
    """Serve the console on ``app`` (see the module docstring)."""
    app.include_router(console_api.router, prefix=API_PREFIX)
    if not (uplot_dist / "uPlot.esm.js").exists():
        logger.warning("console: %s is missing (run `make install`); the charts will not load",
                       uplot_dist)
    app.mount(f"{CONSOLE_PATH}/vendor/uplot",
              StaticFiles(directory=uplot_dist, check_dir=False), name="console-uplot")
    app.mount(CONSOLE_PATH, StaticFiles(directory=public, html=True), name="console")
    app.add_api_route("/", _to_console, methods=["GET"], include_in_schema=False)
    _stop_view3d_on_shutdown(app)


def _to_console() -> RedirectResponse:
    return RedirectResponse(f"{CONSOLE_PATH}/")


def _stop_view3d_on_shutdown(app: FastAPI) -> None:
    """Wrap the app's lifespan so a 3D view started while it ran is stopped with it."""
    inner = app.router.lifespan_context

    @asynccontextmanager
    async def lifespan(application: Any) -> AsyncIterator[Any]:
        async with inner(application) as state:
            try:
                yield state
            finally:
                view = getattr(application.state, "view3d", None)
                if view is not None:
                    application.state.view3d = None
                    view.stop()

    app.router.lifespan_context = lifespan
