# hordewatch on PostgreSQL: the database, `hordewatch serve` (stores readings, answers REST,
# WebSocket and the dashboard; learns nothing) and `hordewatch worker` processes (learn the
# devices they hold leases on). `docker compose up --scale worker=3` (set HORDEWATCH_ADMIN_TOKEN
# first). More than one `app` needs a load balancer in front (its port is published once here).
# Not run on the development machines (no Docker engine): see README "Running in production".
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: hordewatch
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-hordewatch}
      POSTGRES_DB: hordewatch
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U hordewatch -d hordewatch"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  app:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      HORDEWATCH_DATABASE_URL: postgresql+psycopg://hordewatch:${POSTGRES_PASSWORD:-hordewatch}@db:5432/hordewatch
      HORDEWATCH_ADMIN_TOKEN: ${HORDEWATCH_ADMIN_TOKEN:?set HORDEWATCH_ADMIN_TOKEN}
      HORDEWATCH_VIEWER_TOKEN: ${HORDEWATCH_VIEWER_TOKEN:-}
      HORDEWATCH_HOST: 0.0.0.0
      HORDEWATCH_PORT: "8000"
      HORDEWATCH_DATA_DIR: /var/lib/hordewatch
      HORDEWATCH_LOG_LEVEL: ${HORDEWATCH_LOG_LEVEL:-info}
      HORDEWATCH_LOG_FORMAT: ${HORDEWATCH_LOG_FORMAT:-json}
      HORDEWATCH_METRICS_PUBLIC: ${HORDEWATCH_METRICS_PUBLIC:-false}
      HORDEWATCH_RATE_LIMIT_READINGS_PER_SECOND: ${HORDEWATCH_RATE_LIMIT_READINGS_PER_SECOND:-1000}
      HORDEWATCH_SHUTDOWN_DRAIN_SECONDS: ${HORDEWATCH_SHUTDOWN_DRAIN_SECONDS:-10}
      HORDEWATCH_LEARNERS: external  # the worker service learns
    ports:
      - "8000:8000"
    volumes:
      - app-data:/var/lib/hordewatch
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=4).status != 200)"]
      interval: 10s
      timeout: 5s
      start_period: 60s
      retries: 3
    # SIGTERM, then up to the drain (10 s) + uvicorn's graceful timeout (30 s) before SIGKILL.
    stop_grace_period: 45s
    restart: unless-stopped

  worker:
    build: .
    command: ["hordewatch", "worker"]
    depends_on:
      db:
        condition: service_healthy
      app:
        condition: service_healthy  # the server migrates the schema; a worker refuses an old one
    environment:
      HORDEWATCH_DATABASE_URL: postgresql+psycopg://hordewatch:${POSTGRES_PASSWORD:-hordewatch}@db:5432/hordewatch
      HORDEWATCH_DATA_DIR: /var/lib/hordewatch
      HORDEWATCH_LOG_LEVEL: ${HORDEWATCH_LOG_LEVEL:-info}
      HORDEWATCH_LOG_FORMAT: ${HORDEWATCH_LOG_FORMAT:-json}
      HORDEWATCH_LEASE_SECONDS: ${HORDEWATCH_LEASE_SECONDS:-10}
    # no HTTP port: the image's /ready health check does not apply
    healthcheck:
      disable: true
    # SIGTERM: final checkpoints, leases released (HORDEWATCH_WORKER_STOP_SECONDS, 4 s)
    stop_grace_period: 15s
    restart: unless-stopped

volumes:
  db-data:
  app-data:
