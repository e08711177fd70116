# trackbench: the test-management server and the bench worker share this image (docker-compose.yml
# runs both). Built from the repository root: docker build -t trackbench .
FROM python:3.11-slim

# The editable install keeps the sources (and migrations/, which the server applies at start-up)
# in /opt/trackbench, where the code finds them.
WORKDIR /opt/trackbench
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY core ./core
COPY drivers ./drivers
COPY migrations ./migrations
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
