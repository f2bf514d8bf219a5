# HE-LRR Studio as a clinic would deploy it: PostgreSQL, Redis, the backend, a simulated robot.
#
# Secrets come from the environment or a `.env` file next to this one, never from this file:
#   POSTGRES_PASSWORD=<random>            required
#   HELRR_SECRET_KEY=<random, 32+ chars>  optional: generated into the backend's volume if unset
# The simulated controller authenticates with a robot token kept in a file:
#   docker compose run --rm backend helrr robot register sim-1   # prints the token once
#   (save it to ./robot_token, or point HELRR_ROBOT_TOKEN_FILE at it), then `docker compose up`.
# The backend speaks plain HTTP on port 8000 and sets Secure cookies (production): put a
# TLS-terminating proxy in front of it, or set HELRR_ENVIRONMENT=development on a laptop.

name: helrr-studio

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_DB: helrr
      POSTGRES_USER: helrr
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in the environment or .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U helrr -d helrr"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s

  redis:
    image: redis:7
    restart: unless-stopped
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  backend:
    build:
      context: .
      dockerfile: Dockerfile
    image: helrr-studio:latest
    restart: unless-stopped
    command: ["sh", "-c", "helrr db upgrade && exec helrr serve --host 0.0.0.0 --port 8000"]
    environment:
      DATABASE_URL: postgresql+psycopg://helrr:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}@postgres:5432/helrr
      REDIS_URL: redis://redis:6379/0
      HELRR_ENVIRONMENT: ${HELRR_ENVIRONMENT:-production}
      HELRR_SECRET_KEY: ${HELRR_SECRET_KEY:-}
      HELRR_ALLOWED_ORIGINS: ${HELRR_ALLOWED_ORIGINS:-}
      HELRR_DATA_DIR: /data
    volumes:
      - backend-data:/data
    ports:
      - "${HELRR_PORT:-8000}:8000"
      # The robot link, served by the backend's link worker apart from the API (controllers
      # on the clinic network dial ws://HOST:8001).
      - "${HELRR_LINK_PORT:-8001}:8001"
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=3)"
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s

  controller-sim:
    image: helrr-studio:latest
    restart: unless-stopped
    command:
      - helrr
      - controller
      - --device
      - /src/controller/devices/helrr-sim.toml
      - --backend
      - ws://backend:8001
      - --robot-token-file
      - /run/secrets/robot_token
    environment:
      HELRR_DATA_DIR: /data
    volumes:
      - controller-data:/data
    secrets:
      - robot_token
    depends_on:
      backend:
        condition: service_healthy

secrets:
  robot_token:
    file: ${HELRR_ROBOT_TOKEN_FILE:-./robot_token}

volumes:
  postgres-data:
  backend-data:
  controller-data:
