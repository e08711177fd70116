# A lab deployment: PostgreSQL (the official image), the test-management server, two emulated
# bench workers and the emulated chamber PLC. Secrets go into a .env file beside this one (never
# commit it):
#
#     python3 -c 'import secrets; print(f"TRACKBENCH_WORKER_KEY={secrets.token_hex(32)}\n"
#                 f"POSTGRES_PASSWORD={secrets.token_hex(16)}")' > .env
#     docker compose -f docker-compose.lab.yml up --build -d
#     docker compose -f docker-compose.lab.yml logs server | grep password   # first admin's
#
# The benches `bench-1` and `bench-2` are added once by an admin (POST /api/benches, see
# docs/server.md "A lab deployment"); until then their workers are refused and retry. Backup
# and restore with pg_dump / pg_restore: docs/server.md.

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: trackbench
      POSTGRES_DB: trackbench
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
      - ./backups:/backups  # where pg_dump writes (docs/server.md)
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "trackbench", "-d", "trackbench"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  server:
    build: .
    image: trackbench
    command: ["trackbench", "serve"]
    environment:
      TRACKBENCH_DATABASE: postgresql+psycopg://trackbench:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/trackbench
      TRACKBENCH_HOST: 0.0.0.0
      TRACKBENCH_PORT: "8000"
      TRACKBENCH_WORKER_LISTEN: 0.0.0.0:7000
      TRACKBENCH_LOCAL_WORKERS: "0"  # each bench's worker is a service below
      TRACKBENCH_WORKER_KEY: ${TRACKBENCH_WORKER_KEY:?set TRACKBENCH_WORKER_KEY in .env}
    ports:
      - "${TRACKBENCH_PORT:-8000}:8000"
    volumes:
      - trackbench-archive:/archive  # `trackbench runs archive --to /archive/...`
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health')"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  bench-1:
    image: trackbench
    command: ["trackbench", "worker", "--kind", "emulated"]
    environment:
      TRACKBENCH_BENCH: bench-1
      TRACKBENCH_CONNECT: server:7000
      TRACKBENCH_WORKER_KEY: ${TRACKBENCH_WORKER_KEY:?set TRACKBENCH_WORKER_KEY in .env}
    depends_on:
      server:
        condition: service_healthy
    healthcheck:  # healthy while the server sees this bench's worker (idle or running)
      test: ["CMD", "python", "-c",
             "import json, urllib.request; h = json.load(urllib.request.urlopen('http://server:8000/api/health')); assert h['benches'].get('bench-1') not in (None, 'offline')"]
      interval: 10s
      timeout: 5s
      retries: 6
    # The worker reconnects by itself after a lost connection; restarted if it exits.
    restart: unless-stopped

  bench-2:
    image: trackbench
    command: ["trackbench", "worker", "--kind", "emulated"]
    environment:
      TRACKBENCH_BENCH: bench-2
      TRACKBENCH_CONNECT: server:7000
      TRACKBENCH_WORKER_KEY: ${TRACKBENCH_WORKER_KEY:?set TRACKBENCH_WORKER_KEY in .env}
    depends_on:
      server:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import json, urllib.request; h = json.load(urllib.request.urlopen('http://server:8000/api/health')); assert h['benches'].get('bench-2') not in (None, 'offline')"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  chamber:
    image: trackbench
    command: ["trackbench", "chamber", "emulate", "--host", "0.0.0.0", "--port", "5020"]
    ports:
      - "${CHAMBER_PORT:-5020}:5020"
    depends_on:
      server:
        condition: service_started  # for the image it builds
    healthcheck:  # the Modbus TCP port takes connections
      test: ["CMD", "python", "-c",
             "import socket; socket.create_connection(('127.0.0.1', 5020), timeout=3).close()"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

volumes:
  postgres-data:
  trackbench-archive:
