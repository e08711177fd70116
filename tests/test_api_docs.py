"""The interactive API docs at /docs, on a real uvicorn server (in a thread, no bench worker):
Swagger UI comes from web/node_modules (installed from the lock file), never from a CDN, since
benches often have no internet. Without node_modules, /docs answers 503 and the server still runs.
"""

from __future__ import annotations

from collections.abc import Iterator
from html.parser import HTMLParser
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest
from fastapi import FastAPI

from app.server import ServerThread, create_app, mount_docs
from tests.test_console import browser  # noqa: F401 (the browser fixture)

pytestmark = pytest.mark.integration

# What a page of Swagger UI loads, and the smallest size that is the real file.
CONTENT_TYPES = {".js": ("javascript", 100_000), ".css": ("text/css", 10_000),
                 ".png": ("image/png", 100)}


class _AssetUrls(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [value for name, value in attrs if name in ("src", "href") and value]


def asset_urls(html: str) -> list[str]:
    parser = _AssetUrls()
    parser.feed(html)
    return parser.urls


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerThread]:
    url = f"sqlite:///{tmp_path_factory.mktemp('api-docs')}/docs.db"
    with ServerThread(create_app(url, spawn_local_workers=False)) as running:
        yield running


@pytest.fixture(scope="module")
def http(server: ServerThread) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30) as client:  # no token: docs are public
        yield client


def test_docs_load_only_local_assets(http: httpx.Client) -> None:
    page = http.get("/docs")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    urls = asset_urls(page.text)
    assert sorted(urls) == ["/docs/assets/favicon-32x32.png", "/docs/assets/swagger-ui-bundle.js",
                            "/docs/assets/swagger-ui.css"]
    assert "cdn.jsdelivr.net" not in page.text and "'/api/openapi.json'" in page.text
    for url in urls:
        assert not urlsplit(url).scheme and not urlsplit(url).netloc, url
        answer = http.get(url)
        kind, size = CONTENT_TYPES[Path(url).suffix]
        assert answer.status_code == 200, (url, answer.text)
        assert kind in answer.headers["content-type"] and len(answer.content) > size, url


def test_only_the_listed_assets_are_served(http: httpx.Client) -> None:
    for name in ("package.json", "index.html", "swagger-ui-bundle.js.map", "..%2Fpackage.json"):
        answer = http.get(f"/docs/assets/{name}")
        assert answer.status_code == 404, (name, answer.status_code)


def test_openapi_schema_and_oauth2_redirect(http: httpx.Client) -> None:
    schema = http.get("/api/openapi.json")
    assert schema.status_code == 200 and schema.json()["info"]["title"] == "trackbench"
    assert not any(path.startswith("/docs") for path in schema.json()["paths"])
    redirect = http.get("/docs/oauth2-redirect")
    assert redirect.status_code == 200 and "oauth2" in redirect.text
    assert http.get("/redoc").status_code == 404


def test_without_node_modules_docs_answer_503(tmp_path: Path) -> None:
    app = FastAPI(openapi_url="/api/openapi.json", docs_url=None, redoc_url=None)
    mount_docs(app, dist=tmp_path / "missing")
    with ServerThread(app) as running, httpx.Client(base_url=running.url) as client:
        for path in ("/docs", "/docs/assets/swagger-ui.css"):
            answer = client.get(path)
            assert answer.status_code == 503, (path, answer.text)
            assert "make install" in answer.json()["detail"]
        assert client.get("/api/openapi.json").status_code == 200  # the server still works


@pytest.mark.browser
def test_docs_render_without_internet(browser: Any, server: ServerThread) -> None:  # noqa: F811
    context = browser.new_context()
    context.set_default_timeout(10_000)
    outside: list[str] = []

    def local_only(route: Any) -> None:  # the lab network: anything not our server fails
        if route.request.url.startswith(server.url):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    context.route("**/*", local_only)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".opblock")
    assert page.locator(".opblock").count() > 10 and page.title() == "trackbench API"
    context.close()
    assert not outside and not errors, (outside, errors)
