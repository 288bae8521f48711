# Parkwise on one Docker host: `cp .env.example .env` (and replace every secret), then
# `docker compose up --build`. The API is on http://localhost:8000.
#
# The same entry points with the same options as `make run` (services/launcher.py), which
# tests/deploy/test_compose.py checks; here the field traffic is the looping demo trace
# and the Zenoh router is zenohd with deploy/zenoh/router.json5 (authentication and ACL).
name: parkwise

x-bus: &bus
  PARKWISE_BUS_CONNECT: tcp/zenoh:7447
  PARKWISE_BUS_OPEN_TIMEOUT_S: "30"

x-service: &service
  image: parkwise:latest
  restart: unless-stopped
  depends_on:
    zenoh:
      condition: service_started

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/parkwise/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh:/etc/parkwise/zenoh:ro
    ports:
      - "7447:7447"
    restart: unless-stopped

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: parkwise
      POSTGRES_DB: parkwise
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "parkwise", "-d", "parkwise"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  migrate:
    image: parkwise:latest
    build:
      context: .
      dockerfile: deploy/Dockerfile
    command: ["db-migrate"]
    environment:
      DATABASE_URL: postgresql+psycopg://parkwise:${POSTGRES_PASSWORD}@postgres:5432/parkwise
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  gateway:
    <<: *service
    command: ["gateway", "uab-campus", "--shards", "2"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: gateway
      PARKWISE_BUS_PASSWORD: ${GATEWAY_BUS_PASSWORD:?set GATEWAY_BUS_PASSWORD in .env}
    healthcheck:
      test: ["CMD", "parkwise", "health", "gateway", "--site", "uab-campus"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 10s

  tracking-0:
    <<: *service
    command: ["tracking", "uab-campus", "--shard", "0", "--shards", "2"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: tracking
      PARKWISE_BUS_PASSWORD: ${TRACKING_BUS_PASSWORD:?set TRACKING_BUS_PASSWORD in .env}
    healthcheck: &tracking-health
      test: ["CMD", "parkwise", "health", "tracking", "--site", "uab-campus"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 10s

  tracking-1:
    <<: *service
    command: ["tracking", "uab-campus", "--shard", "1", "--shards", "2"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: tracking
      PARKWISE_BUS_PASSWORD: ${TRACKING_BUS_PASSWORD:?set TRACKING_BUS_PASSWORD in .env}
    healthcheck: *tracking-health

  # a hot standby per shard: it keeps the owner's snapshots and recent reports and takes
  # the shard over within tens of milliseconds if the owner dies (docs/recovery.md)
  tracking-0-standby:
    <<: *service
    command:
      ["tracking", "uab-campus", "--shard", "0", "--shards", "2", "--instance", "tracking-0-standby"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: tracking
      PARKWISE_BUS_PASSWORD: ${TRACKING_BUS_PASSWORD:?set TRACKING_BUS_PASSWORD in .env}
    healthcheck: *tracking-health

  tracking-1-standby:
    <<: *service
    command:
      ["tracking", "uab-campus", "--shard", "1", "--shards", "2", "--instance", "tracking-1-standby"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: tracking
      PARKWISE_BUS_PASSWORD: ${TRACKING_BUS_PASSWORD:?set TRACKING_BUS_PASSWORD in .env}
    healthcheck: *tracking-health

  parking:
    <<: *service
    command: ["parking", "uab-campus"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: parking
      PARKWISE_BUS_PASSWORD: ${PARKING_BUS_PASSWORD:?set PARKING_BUS_PASSWORD in .env}
      DATABASE_URL: postgresql+psycopg://parkwise:${POSTGRES_PASSWORD}@postgres:5432/parkwise
    depends_on:
      zenoh:
        condition: service_started
      postgres:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "parkwise", "health", "parking", "--site", "uab-campus"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 15s

  api:
    <<: *service
    command: ["api", "--site", "uab-campus", "--port", "8000"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: api
      PARKWISE_BUS_PASSWORD: ${API_BUS_PASSWORD:?set API_BUS_PASSWORD in .env}
      PARKWISE_API_MODE: production
      PARKWISE_API_HOST: 0.0.0.0
      PARKWISE_API_SECRET_KEY: ${API_SECRET_KEY:?set API_SECRET_KEY in .env}
      PARKWISE_API_OPERATORS: ${API_OPERATORS:?set API_OPERATORS in .env}
      PARKWISE_API_PANEL_KEYS: ${API_PANEL_KEYS:?set API_PANEL_KEYS in .env}
      PARKWISE_API_CORS_ORIGINS: ${API_CORS_ORIGINS:-}
    ports:
      - "8000:8000"
    depends_on:
      zenoh:
        condition: service_started
      parking:
        condition: service_healthy
      gateway:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 10s

  replayer:
    <<: *service
    command: ["replay", "/app/var/traces/uab-campus.trace.jsonl", "--loop", "--seq-base", "clock"]
    environment:
      <<: *bus
      PARKWISE_BUS_USER: station
      PARKWISE_BUS_PASSWORD: ${STATION_BUS_PASSWORD:?set STATION_BUS_PASSWORD in .env}
    depends_on:
      gateway:
        condition: service_healthy
      tracking-0:
        condition: service_healthy
      tracking-1:
        condition: service_healthy
      parking:
        condition: service_healthy

volumes:
  pgdata:
