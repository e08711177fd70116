# The test-management server, one emulated bench worker and its emulated environmental chamber
# PLC (Modbus TCP), configured through environment variables. Put the shared worker key in a .env file beside this one (never commit it):
#
#     echo "TRACKBENCH_WORKER_KEY=$(python3 -c 'import secrets; print(secrets.token_hex(32))')" > .env
#     docker compose up --build
#     docker compose logs server | grep password     # the first admin's one-time password
#
# Then open http://localhost:8000/docs (TRACKBENCH_PORT changes the host port). See
# docs/server.md. A real bench's worker runs the same image on the bench's own computer, with
# TRACKBENCH_CONNECT pointing at this server's port 7000.

services:
  server:
    build: .
    image: trackbench
    command: ["trackbench", "serve"]
    environment:
      TRACKBENCH_DATABASE: sqlite:////data/trackbench.db
      TRACKBENCH_HOST: 0.0.0.0
      TRACKBENCH_PORT: "8000"
      TRACKBENCH_WORKER_LISTEN: 0.0.0.0:7000
      TRACKBENCH_LOCAL_WORKERS: "0"  # the bench's worker is its own service below
      TRACKBENCH_WORKER_KEY: ${TRACKBENCH_WORKER_KEY:?set TRACKBENCH_WORKER_KEY in .env}
      TRACKBENCH_CHAMBER: chamber:5020  # the default bench's chamber: the service below
    ports:
      - "${TRACKBENCH_PORT:-8000}:8000"
    volumes:
      - trackbench-data:/data
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health')"]
      interval: 10s
      timeout: 5s
      retries: 6
    restart: unless-stopped

  bench-emulated:
    image: trackbench
    command: ["trackbench", "worker"]
    environment:
      TRACKBENCH_BENCH: emulated
      TRACKBENCH_CONNECT: server:7000
      TRACKBENCH_WORKER_KEY: ${TRACKBENCH_WORKER_KEY:?set TRACKBENCH_WORKER_KEY in .env}
    depends_on:
      server:
        condition: service_healthy
      chamber:
        condition: service_started
    # The worker exits when it loses the server; it reconnects by being restarted.
    restart: unless-stopped

  chamber:
    image: trackbench
    # the emulated chamber PLC (docs/chamber.md): a Modbus TCP server the bench's worker drives
    command: ["trackbench", "chamber", "emulate", "--host", "0.0.0.0", "--port", "5020"]
    restart: unless-stopped

volumes:
  trackbench-data:
