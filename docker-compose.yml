# hordewatch and its PostgreSQL. `docker compose up` (set HORDEWATCH_ADMIN_TOKEN first).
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
      HORDEWATCH_HOST: 0.0.0.0
      HORDEWATCH_PORT: "8000"
      HORDEWATCH_DATA_DIR: /var/lib/hordewatch
    ports:
      - "8000:8000"
    volumes:
      - app-data:/var/lib/hordewatch
    restart: unless-stopped

volumes:
  db-data:
  app-data:
