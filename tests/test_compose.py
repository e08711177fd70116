"""docker-compose.yml and the Dockerfile, checked without Docker (there is none here): the
services' commands are real CLI subcommands with the options they mean, the environment
variables they set are read by the code, the ports line up, no secret is committed."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from app.cli import build_parser
from app.server import create_app

pytestmark = pytest.mark.unit

REPO = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
DOCKERFILE = (REPO / "Dockerfile").read_text()
SUBSTITUTION = re.compile(r"\$\{(\w+)(?::?[-?][^}]*)?\}")


def code_text() -> str:
    return "\n".join(p.read_text() for folder in ("app", "core", "drivers")
                     for p in (REPO / folder).rglob("*.py"))


def substituted(value: str, values: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default} and ${VAR:?error} with ``values`` (else defaults)."""
    def one(match: re.Match) -> str:
        name, rest = match.group(1), match.group(0)[len(match.group(1)) + 2:-1]
        if name in values:
            return values[name]
        return rest[2:] if rest.startswith(":-") else ""
    return SUBSTITUTION.sub(one, value)


def parsed(service: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> Any:
    """The service's command as the CLI parses it, in the service's environment."""
    for name, value in service.get("environment", {}).items():
        monkeypatch.setenv(name, substituted(str(value), {"TRACKBENCH_WORKER_KEY": "k"}))
    command = service["command"]
    assert command[0] == "trackbench"
    return build_parser().parse_args(command[1:])


def test_services() -> None:
    services = COMPOSE["services"]
    assert set(services) == {"server", "bench-emulated", "chamber"}
    assert services["server"]["build"] == "."
    assert services["bench-emulated"]["image"] == services["server"]["image"]
    assert services["bench-emulated"]["depends_on"]["server"]["condition"] == "service_healthy"
    assert "trackbench-data" in COMPOSE["volumes"]


def test_server_command_and_ports(monkeypatch: pytest.MonkeyPatch) -> None:
    server = COMPOSE["services"]["server"]
    args = parsed(server, monkeypatch)
    assert args.handler.__name__ == "cmd_serve"
    assert (args.host, args.no_local_workers) == ("0.0.0.0", True)
    published = substituted(server["ports"][0], {}).split(":")
    assert published == ["8000", str(args.port)]
    volume, mount = server["volumes"][0].split(":")
    assert args.database is None  # from the environment, as the storage reads it:
    assert server["environment"]["TRACKBENCH_DATABASE"].startswith(f"sqlite:///{mount}/")
    assert args.worker_listen == ("0.0.0.0", 7000)
    health = " ".join(server["healthcheck"]["test"])
    url = re.search(r"http://127\.0\.0\.1:(\d+)(/\S+?)'", health)
    assert url and int(url.group(1)) == args.port
    assert url.group(2) in create_app("sqlite://").openapi()["paths"]


def test_worker_command_reaches_the_server(monkeypatch: pytest.MonkeyPatch) -> None:
    worker = COMPOSE["services"]["bench-emulated"]
    args = parsed(worker, monkeypatch)
    assert args.handler.__name__ == "cmd_worker"
    assert args.bench == "emulated"  # the bench the server creates when there is none
    host, port = args.connect
    assert host == "server"
    listen = COMPOSE["services"]["server"]["environment"]["TRACKBENCH_WORKER_LISTEN"]
    assert listen.endswith(f":{port}")
    assert str(port) in DOCKERFILE.split("EXPOSE", 1)[1].splitlines()[0].split()


def test_the_chamber_service_is_the_default_benchs_chamber(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.chamber_run import default_chamber

    chamber = COMPOSE["services"]["chamber"]
    assert chamber["image"] == COMPOSE["services"]["server"]["image"]
    args = parsed(chamber, monkeypatch)
    assert args.handler.__name__ == "cmd_chamber_emulate" and args.host == "0.0.0.0"
    setting = COMPOSE["services"]["server"]["environment"]["TRACKBENCH_CHAMBER"]
    assert default_chamber(setting) == {"host": "chamber", "port": args.port}
    assert "chamber" in COMPOSE["services"]["bench-emulated"]["depends_on"]


def test_environment_variables_exist_in_the_code() -> None:
    code = code_text()
    names = {name for service in COMPOSE["services"].values()
             for name in service.get("environment", {})}
    names |= set(SUBSTITUTION.findall((REPO / "docker-compose.yml").read_text()))
    names |= set(re.findall(r"\b(TRACKBENCH_\w+)=", DOCKERFILE))
    assert names >= {"TRACKBENCH_DATABASE", "TRACKBENCH_WORKER_KEY", "TRACKBENCH_PORT"}
    for name in names:
        assert f'"{name}"' in code, f"{name} is set for the containers but no code reads it"


def test_no_secret_is_committed() -> None:
    for service in COMPOSE["services"].values():
        key = service.get("environment", {}).get("TRACKBENCH_WORKER_KEY")
        if key is not None:
            assert key.startswith("${TRACKBENCH_WORKER_KEY:?"), key  # from .env, required
    assert "TRACKBENCH_WORKER_KEY" not in DOCKERFILE


def test_dockerfile(monkeypatch: pytest.MonkeyPatch) -> None:
    base = re.search(r"^FROM python:(\d+)\.(\d+)", DOCKERFILE, re.M)
    requires = yaml.safe_load('"' + re.search(r'requires-python = "(.*)"',
                                              (REPO / "pyproject.toml").read_text()).group(1)
                              + '"')
    assert base and requires == f">={base.group(1)}.{base.group(2)}"
    for line in re.findall(r"^COPY (?!--from)(.+) \S+$", DOCKERFILE, re.M):
        for source in line.split():
            assert (REPO / source).exists(), source
    # what the server serves from web/: the console and the JS packages of the lock file
    assert re.search(r"^FROM node:\d+\S* AS web$", DOCKERFILE, re.M)
    assert "RUN npm ci" in DOCKERFILE and "web/package-lock.json" in DOCKERFILE
    assert re.search(r"^COPY web/public \./web/public$", DOCKERFILE, re.M)
    assert re.search(r"^COPY --from=web /web/node_modules \./web/node_modules$", DOCKERFILE, re.M)
    cmd = yaml.safe_load(re.search(r"^CMD (\[.*\])$", DOCKERFILE, re.M).group(1))
    env = dict(re.findall(r"\b(TRACKBENCH_\w+)=(\S+)", DOCKERFILE))
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    args = build_parser().parse_args(cmd[1:])
    assert args.handler.__name__ == "cmd_serve" and args.host == "0.0.0.0"
    assert str(args.port) in DOCKERFILE.split("EXPOSE", 1)[1].splitlines()[0].split()
    assert "migrations" in DOCKERFILE and "-e ." in DOCKERFILE  # migrations stay findable
