# trackbench: the test-management server and the bench worker share this image (docker-compose.yml
# runs both). Built from the repository root: docker build -t trackbench .

# The console's and /docs' JavaScript: from the npm registry, by the committed lock file.
FROM node:20-slim AS web
WORKDIR /web
COPY web/package.json web/package-lock.json ./
RUN npm ci --no-audit --no-fund

FROM python:3.11-slim

# The editable install keeps the sources (and migrations/, which the server applies at start-up)
# in /opt/trackbench, where the code finds them.
WORKDIR /opt/trackbench
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY core ./core
COPY drivers ./drivers
COPY migrations ./migrations
COPY web/public ./web/public
COPY --from=web /web/node_modules ./web/node_modules
RUN pip install --no-cache-dir -e . \
    && useradd --create-home --uid 1000 trackbench \
    && mkdir -p /data && chown trackbench /data \
    && chown -R trackbench /opt/trackbench

USER trackbench
ENV TRACKBENCH_DATABASE=sqlite:////data/trackbench.db \
    TRACKBENCH_HOST=0.0.0.0 \
    TRACKBENCH_PORT=8000
VOLUME ["/data"]
# 8000: HTTP API and WebSocket; 7000: where bench workers connect (TRACKBENCH_WORKER_LISTEN)
EXPOSE 8000 7000
CMD ["trackbench", "serve"]
