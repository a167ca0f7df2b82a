# One image for the router and every service (deploy/compose.yaml). The build context is the checkout; .dockerignore
# keeps .venv, .git, runs/, deploy/certs/ and every *.key out of it.
FROM python:3.11-slim
WORKDIR /app
COPY . /app
RUN pip install --no-cache-dir ".[opcua]" \
    && useradd --system --uid 10001 --user-group --home-dir /app --no-create-home --shell /usr/sbin/nologin twinsync \
    && mkdir -p /app/runs && chown twinsync:twinsync /app/runs
# The default user; compose runs each service as the host's TWINSYNC_UID:TWINSYNC_GID (default 10001) so that it
# can read the mounted keys (mode 0600) and write ./runs.
USER 10001:10001
ENV PYTHONUNBUFFERED=1
# Healthy while the container's service (PID 1) is a twinsync process and the package imports.
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
    CMD ["python", "-c", "import sys, twinsync; sys.exit(b'twinsync' not in open('/proc/1/cmdline', 'rb').read())"]
