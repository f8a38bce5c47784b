# The service on PostgreSQL:  OSCL_DB_PASSWORD=... docker compose up --build
# then create accounts inside the app container:
#   docker compose exec app sh -c 'printf "%s\n" "$PW" | oscl users add alice --role admin --password-stdin'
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
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - appdata:/srv/oscl/data
volumes:
  pgdata:
  appdata:
