# PostgreSQL + one explorer (creates/resumes the run and works on it) + N extra workers + the HTTP service.
#
#   docker compose -f docker/compose.yaml up --build --scale worker=4
#   open http://localhost:8000/        (the dashboard; API docs at /docs)
#
# Settings come from the environment (or a .env file next to this one):
#   HYDRA_SYSTEM (paper24), HYDRA_MAX_MINIMA (50), HYDRA_SEED (0), HYDRA_PORT (8000),
#   HYDRA_BIND (127.0.0.1: the API is reachable from this host only; 0.0.0.0 publishes it on every interface)
# Every hydra-db command that takes --db reads HYDRA_DB_URL when --db is not given, and so does the service
# (with HYDRA_SERVICE_<NAME> for its other settings, service/settings.py).
x-hydra: &hydra
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: hydra-db:latest
  environment:
    HYDRA_DB_URL: postgresql+psycopg://hydra:hydra@postgres:5432/hydra
  depends_on:
    postgres:
      condition: service_healthy

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: hydra
      POSTGRES_PASSWORD: hydra
      POSTGRES_DB: hydra
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U hydra -d hydra"]
      interval: 2s
      timeout: 3s
      retries: 30

  # Creates the run on first start (descending the start configuration), resumes it afterwards, and runs one
  # local worker until a stop rule holds. Re-running `up` continues where it stopped.
  explorer:
    <<: *hydra
    entrypoint: ["sh", "-c"]
    command:
      - >-
        hydra-db init &&
        exec hydra-db explore --system "$${HYDRA_SYSTEM:-paper24}"
        --max-minima "$${HYDRA_MAX_MINIMA:-50}" --seed "$${HYDRA_SEED:-0}" --workers 1 --quiet
    environment:
      HYDRA_DB_URL: postgresql+psycopg://hydra:hydra@postgres:5432/hydra
      HYDRA_SYSTEM: ${HYDRA_SYSTEM:-paper24}
      HYDRA_MAX_MINIMA: ${HYDRA_MAX_MINIMA:-50}
      HYDRA_SEED: ${HYDRA_SEED:-0}
    restart: "no"
    # exec above: explore itself gets the SIGTERM (not sh), stops its worker after the current task and exits
    stop_signal: SIGTERM
    stop_grace_period: 2m

  # Extra workers (scale with --scale worker=N). Until the explorer has created the run a worker exits with
  # status 1 ("no run yet") and is restarted; once the run is finished it exits 0 and stays down.
  worker:
    <<: *hydra
    entrypoint: ["sh", "-c"]
    command: ['exec hydra-db worker']
    restart: on-failure
    stop_signal: SIGTERM
    stop_grace_period: 2m  # SIGTERM: the worker finishes its current task (a second SIGTERM releases it)

  api:
    <<: *hydra
    entrypoint: ["sh", "-c"]
    command: ['hydra-db init && exec hydra-db serve --host 0.0.0.0 --port 8000']
    ports:
      - "${HYDRA_BIND:-127.0.0.1}:${HYDRA_PORT:-8000}:8000"
    restart: unless-stopped

volumes:
  pgdata:
