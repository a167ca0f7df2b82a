# One image for the router and every service (deploy/compose.yaml).
FROM python:3.11-slim
WORKDIR /app
COPY . /app
RUN pip install --no-cache-dir . && mkdir -p /app/runs
