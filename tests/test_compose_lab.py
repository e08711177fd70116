"""docker-compose.lab.yml, checked without Docker (there is none here): PostgreSQL from the
official image, the server on it, two bench workers and the emulated chamber; every command a
real CLI subcommand with the options it means, healthchecks, start order, volumes, no secret
committed."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy.engine import make_url

from app.cli import build_parser
from app.server import create_app
from tests.test_compose import code_text, substituted

pytestmark = pytest.mark.unit

REPO = Path(__file__).resolve().parents[1]
TEXT = (REPO / "docker-compose.lab.yml").read_text()
LAB = yaml.safe_load(TEXT)
SERVICES = LAB["services"]
WORKERS = ("bench-1", "bench-2")
SECRETS = {"TRACKBENCH_WORKER_KEY": "k", "POSTGRES_PASSWORD": "pw"}


def parsed(service: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> Any:
    """The service's command as the CLI parses it, in the service's environment."""
    for name, value in service.get("environment", {}).items():
        monkeypatch.setenv(name, substituted(str(value), SECRETS))
    command = service["command"]
    assert command[0] == "trackbench"
    return build_parser().parse_args(command[1:])


def health_command(service: dict[str, Any]) -> str:
    test = service["healthcheck"]["test"]
    assert test[0] == "CMD"
    return " ".join(test[1:])


def test_services_order_and_volumes() -> None:
    assert set(SERVICES) == {"postgres", "server", *WORKERS, "chamber"}
    assert re.fullmatch(r"postgres:\d+", SERVICES["postgres"]["image"])  # the official image
    assert SERVICES["server"]["build"] == "."
    for name in (*WORKERS, "chamber"):
        assert SERVICES[name]["image"] == SERVICES["server"]["image"]
    assert SERVICES["server"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in WORKERS:
        assert SERVICES[name]["depends_on"]["server"]["condition"] == "service_healthy"
    named = {entry.split(":")[0] for service in SERVICES.values()
             for entry in service.get("volumes", []) if not entry.startswith(".")}
    assert named == set(LAB["volumes"]) == {"postgres-data", "trackbench-archive"}
    data = [v for v in SERVICES["postgres"]["volumes"] if v.startswith("postgres-data:")]
    assert data == ["postgres-data:/var/lib/postgresql/data"]  # the image's PGDATA
    for name, service in SERVICES.items():
        assert "healthcheck" in service, name
        assert service["restart"] == "unless-stopped", name


def test_the_server_uses_the_postgres_service(monkeypatch: pytest.MonkeyPatch) -> None:
    server, postgres = SERVICES["server"], SERVICES["postgres"]
    args = parsed(server, monkeypatch)
    assert args.handler.__name__ == "cmd_serve"
    assert (args.host, args.no_local_workers, args.worker_listen) == ("0.0.0.0", True,
                                                                      ("0.0.0.0", 7000))
    url = make_url(substituted(server["environment"]["TRACKBENCH_DATABASE"], SECRETS))
    env = postgres["environment"]
    assert url.drivername == "postgresql+psycopg" and url.host == "postgres"
    assert (url.username, url.database) == (env["POSTGRES_USER"], env["POSTGRES_DB"])
    assert url.password == "pw" and "POSTGRES_PASSWORD" in env["POSTGRES_PASSWORD"]
    assert url.port == 5432
    health = health_command(server)
    found = re.search(r"http://127\.0\.0\.1:(\d+)(/\S+?)'", health)
    assert found and int(found.group(1)) == args.port
    assert found.group(2) in create_app("sqlite://").openapi()["paths"]
    assert health_command(postgres) == (f"pg_isready -U {env['POSTGRES_USER']} "
                                        f"-d {env['POSTGRES_DB']}")


def test_two_bench_workers_reach_the_server(monkeypatch: pytest.MonkeyPatch) -> None:
    benches = []
    for name in WORKERS:
        worker = SERVICES[name]
        args = parsed(worker, monkeypatch)
        assert args.handler.__name__ == "cmd_worker"
        assert args.kind == "emulated" and not args.no_reconnect  # reconnects on its own
        assert args.connect == ("server", 7000)
        # healthy when the server's /api/health sees its own bench's worker
        health = health_command(worker)
        assert "http://server:8000/api/health" in health and f"'{args.bench}'" in health
        benches.append(args.bench)
    assert benches == list(WORKERS)  # each its own bench


def test_the_chamber_is_the_emulated_plc(monkeypatch: pytest.MonkeyPatch) -> None:
    chamber = SERVICES["chamber"]
    args = parsed(chamber, monkeypatch)
    assert args.handler.__name__ == "cmd_chamber_emulate"
    assert args.host == "0.0.0.0"
    assert substituted(chamber["ports"][0], {}) == f"5020:{args.port}"
    assert f"('127.0.0.1', {args.port})" in health_command(chamber)


def test_environment_variables_exist_and_no_secret_is_committed() -> None:
    code = code_text()
    names = {name for service in SERVICES.values() for name in service.get("environment", {})
             if name.startswith("TRACKBENCH_")}
    for name in names:
        assert f'"{name}"' in code, f"{name} is set for the containers but no code reads it"
    for service in SERVICES.values():
        for name, value in service.get("environment", {}).items():
            if name in SECRETS:
                assert str(value).startswith(f"${{{name}:?"), (name, value)  # from .env
    assert "${POSTGRES_PASSWORD:?" in SERVICES["server"]["environment"]["TRACKBENCH_DATABASE"]
