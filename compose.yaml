# exotune with PostgreSQL: `docker compose up -d --build` (README, "Deploy with docker compose").
# Every password and secret comes from the environment or from a .env file beside this one
# (copy .env.example); none has a default, and compose refuses to start while one is unset
# or empty. The app is published on 127.0.0.1 only: put a TLS reverse proxy in front of it
# to serve other machines.
name: exotune

services:
  db:
    image: postgres:15-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: exotune
      POSTGRES_DB: exotune
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      # Over TCP: while the image initialises a new volume its server listens on the Unix
      # socket only, so this passes once the real server is up.
      test: ["CMD", "pg_isready", "--host=127.0.0.1", "--username=exotune", "--dbname=exotune"]
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 60s
    # No ports: only the app reaches the database, on this project's network.

  app:
    build: .
    image: exotune:local
    restart: unless-stopped
    # A real init as PID 1: reaps the experiment workers' children, forwards the stop signal.
    init: true
    depends_on:
      db:
        condition: service_healthy
    environment:
      EXOTUNE_DATABASE_URL: postgresql+psycopg://exotune:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env (see .env.example)}@db:5432/exotune
      EXOTUNE_SECRET_KEY: ${EXOTUNE_SECRET_KEY:?set EXOTUNE_SECRET_KEY in .env (at least 32 random characters, see .env.example)}
      # The first start creates this admin account; later changes here do nothing (change the
      # password in the dashboard or the API).
      EXOTUNE_ADMIN_EMAIL: ${EXOTUNE_ADMIN_EMAIL:?set EXOTUNE_ADMIN_EMAIL in .env (see .env.example)}
      EXOTUNE_ADMIN_PASSWORD: ${EXOTUNE_ADMIN_PASSWORD:?set EXOTUNE_ADMIN_PASSWORD in .env (see .env.example)}
      # A clinic's database starts without the demo patient unless asked for.
      EXOTUNE_CREATE_DEMO: ${EXOTUNE_CREATE_DEMO:-false}
      EXOTUNE_DB_WAIT_TIMEOUT: ${EXOTUNE_DB_WAIT_TIMEOUT:-60}
    ports:
      - "${EXOTUNE_PUBLISH_ADDRESS:-127.0.0.1}:${EXOTUNE_PUBLISH_PORT:-8000}:8000"
    # The device loops run under SCHED_RR where the process may (EXOTUNE_SESSION_RT_PRIORITY,
    # 10 by default): for a user that is not root, the real-time priority limit allows it.
    ulimits:
      rtprio: 10
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    stop_grace_period: 30s

volumes:
  db-data:
