# oscl service image: `docker compose up` runs it with PostgreSQL (see docker-compose.yml).

# The label page's 3D viewer loads three.js from static/vendor/ (git-ignored): the same
# pinned package scripts/vendor-js installs, fetched in a Node stage so that the service
# image carries no Node.
FROM node:22-slim AS vendor-js
WORKDIR /src
COPY package.json package-lock.json ./
COPY scripts/vendor-js scripts/vendor-js
RUN bash scripts/vendor-js

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 XDG_CACHE_HOME=/srv/oscl/cache
WORKDIR /srv/oscl
COPY pyproject.toml README.md alembic.ini ./
COPY oscl_core oscl_core
COPY app app
COPY migrations migrations
COPY templates templates
COPY static static
COPY --from=vendor-js /src/static/vendor static/vendor
# Editable, so that the Alembic scripts in ./migrations sit next to the package.
RUN pip install --no-cache-dir -e '.[postgres]' \
 && python -c "import oscl_core; oscl_core.warm_up()" \
 && python -c "from app.services.dictionaries import load_dictionaries; from app.settings import Settings; load_dictionaries(None, Settings().cache_dir)"
RUN useradd --system --home /srv/oscl oscl && mkdir -p /srv/oscl/data && chown -R oscl /srv/oscl
USER oscl
EXPOSE 8000
CMD ["oscl", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/srv/oscl/data"]
