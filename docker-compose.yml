# Postgres + the API. The jobs issue adds redis, minio and workers.
services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: navloc
      POSTGRES_PASSWORD: navloc
      POSTGRES_DB: navloc
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U navloc -d navloc"]
      interval: 5s
      timeout: 3s
      retries: 20

  api:
    build: .
    command: navloc serve --host 0.0.0.0 --port 8000
    environment:
      NAVLOC_DATABASE_URL: postgresql+psycopg://navloc:navloc@postgres:5432/navloc
      NAVLOC_DATA_DIR: /data
    volumes:
      - navloc-data:/data
    ports:
      - "8000:8000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health')"]
      interval: 10s
      timeout: 5s
      retries: 10

volumes:
  pgdata:
  navloc-data:
