# The service on PostgreSQL:  OSCL_DB_PASSWORD=... docker compose up --build
# (Compose v2, the `docker compose` plugin; Debian's older package is `docker-compose`:
# the same commands with a hyphen.) Then create accounts in the app container; the
# password is read from your shell's $PW and piped in (-T: no terminal):
#   printf '%s\n' "$PW" | docker compose exec -T app oscl users add alice --role admin --password-stdin
#   docker compose exec app oscl keys add robot-1
# What the `api` and `writer` services of the roles profile share (below). Every
# replica needs the same database URL and nothing else in common: sessions, bearer tokens,
# CSRF and API keys are stored as digests in PostgreSQL, not signed with a per-process
# secret, so a sign-in on one api replica is good on the other.
x-oscl-role: &oscl-role
  build: .
  command: ["oscl", "serve", "--host", "0.0.0.0", "--port", "8000"]
  depends_on:
    db:
      condition: service_healthy
  environment: &oscl-role-env
    OSCL_DATABASE_URL: postgresql+psycopg://oscl:${OSCL_DB_PASSWORD:?set OSCL_DB_PASSWORD}@db:5432/oscl
    OSCL_LOG_FORMAT: json
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
    interval: 5s
    timeout: 5s
    retries: 3
    # The first start migrates the store and loads the kernels: tens of seconds.
    start_period: 120s
  # SIGTERM: a writer finishes the batch in hand and lets its leases go, so the other
  # writer takes its streams at once (app/services/owner.py waits up to 30 s for that).
  stop_grace_period: 40s
  restart: unless-stopped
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
  # The roles profile (README "Roles (PostgreSQL)"): the service split into stateless
  # `api` replicas behind the `lb` and `writer` processes that own the streams, all on
  # the same PostgreSQL, in place of the one `app` process:
  #   OSCL_DB_PASSWORD=... docker compose --profile roles up --build -d lb
  # Name `lb` (it brings `api`, `writer` and `db` along): a bare `--profile roles up`
  # would start `app` too, a `--role all` process, which never runs beside writers (the
  # store's advisory lock turns one of them away). Stop `app` first if it is running.
  # Its own profile rather than `scaled`, since `scaled` adds the worker pool to `app`;
  # the two combine: add `--profile scaled`, OSCL_BROKER_PASSWORD and OSCL_BROKER_URL
  # as above and name `worker` beside `lb`, and the api replicas send features to it.
  # More replicas: `--scale api=3 --scale writer=3`.
  lb:
    image: nginx:1.28  # `resolve` in deploy/nginx.conf needs 1.27.3 or later
    profiles: ["roles"]
    depends_on:
      api:
        condition: service_healthy
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    networks: [front]
    # The same host port as `app`, which is not running in this profile.
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 5s
      retries: 3
    restart: unless-stopped
  api:
    <<: *oscl-role
    profiles: ["roles"]
    depends_on:
      db:
        condition: service_healthy
      writer:
        condition: service_started
    environment:
      <<: *oscl-role-env
      OSCL_ROLE: api
      # Only the lb reaches the api replicas (no published port), over `front`; the
      # client address and scheme it forwards are believed from that network only.
      OSCL_TRUSTED_PROXIES: ${OSCL_FRONT_SUBNET:-172.30.80.0/24}
      OSCL_FORWARD_TIMEOUT_S: ${OSCL_FORWARD_TIMEOUT_S:-10}
      OSCL_BROKER_URL: ${OSCL_BROKER_URL:-}
    networks: [default, front]
    deploy:
      replicas: 2
  writer:
    <<: *oscl-role
    profiles: ["roles"]
    environment:
      <<: *oscl-role-env
      OSCL_ROLE: writer
      OSCL_STREAM_LEASE_S: ${OSCL_STREAM_LEASE_S:-5}
      OSCL_HEARTBEAT_S: ${OSCL_HEARTBEAT_S:-1}
    # No published port: a writer's HTTP is its /healthz, for the healthcheck.
    deploy:
      replicas: 2
networks:
  # The lb and the api replicas only (the writers and the database stay on `default`).
  # A fixed subnet so that OSCL_TRUSTED_PROXIES can name it; pick another with
  # OSCL_FRONT_SUBNET if this one is taken on your host.
  front:
    ipam:
      config:
        - subnet: ${OSCL_FRONT_SUBNET:-172.30.80.0/24}
volumes:
  pgdata:
  appdata:
  rabbitdata:
