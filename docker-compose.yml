# The service on PostgreSQL:  OSCL_DB_PASSWORD=... docker compose up --build
# (Compose v2, the `docker compose` plugin; Debian's older package is `docker-compose`:
# the same commands with a hyphen.) Then create accounts in the app container; the
# password is read from your shell's $PW and piped in (-T: no terminal):
#   printf '%s\n' "$PW" | docker compose exec -T app oscl users add alice --role admin --password-stdin
#   docker compose exec app oscl keys add robot-1
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: oscl
      POSTGRES_DB: oscl
      POSTGRES_PASSWORD: ${OSCL_DB_PASSWORD:?set OSCL_DB_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U oscl -d oscl"]
      interval: 2s
      timeout: 3s
      retries: 30
  app:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      OSCL_DATABASE_URL: postgresql+psycopg://oscl:${OSCL_DB_PASSWORD}@db:5432/oscl
      OSCL_LOG_FORMAT: json
      # The scaled profile: features on the `worker` replicas instead of this container.
      OSCL_BROKER_URL: ${OSCL_BROKER_URL:-}
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - appdata:/srv/oscl/data
  # The scaled profile (feature extraction on a worker pool, README "Feature workers"):
  #   OSCL_DB_PASSWORD=... OSCL_BROKER_PASSWORD=... \
  #   OSCL_BROKER_URL=amqp://oscl:$OSCL_BROKER_PASSWORD@rabbitmq:5672/ \
  #   docker compose --profile scaled up --build --scale worker=4
  # Workers use the image's default dictionaries (the same file, so the same digest, as
  # the app's); with OSCL_DICTIONARIES, give both the same file, at any path: a job names
  # its dictionaries by their SHA-256 (README, "Feature workers").
  rabbitmq:
    image: rabbitmq:3.13
    profiles: ["scaled"]
    environment:
      RABBITMQ_DEFAULT_USER: oscl
      RABBITMQ_DEFAULT_PASS: ${OSCL_BROKER_PASSWORD:?set OSCL_BROKER_PASSWORD}
    volumes:
      - rabbitdata:/var/lib/rabbitmq
    healthcheck:
      test: ["CMD", "rabbitmq-diagnostics", "-q", "ping"]
      interval: 5s
      timeout: 10s
      retries: 30
  worker:
    build: .
    profiles: ["scaled"]
    command: ["oscl", "worker"]
    depends_on:
      rabbitmq:
        condition: service_healthy
    environment:
      OSCL_BROKER_URL: amqp://oscl:${OSCL_BROKER_PASSWORD}@rabbitmq:5672/
      OSCL_LOG_FORMAT: json
    # SIGTERM: the running job is finished and answered before the worker exits.
    stop_grace_period: 90s
    restart: unless-stopped
    deploy:
      replicas: 2
volumes:
  pgdata:
  appdata:
  rabbitdata:
