# polab on one host: PostgreSQL, the server, and N workers.
#   cp deploy/polab.env.example deploy/polab.env      # then set the password
#   docker compose --env-file deploy/polab.env -f deploy/compose.yaml up -d server
#   docker compose --env-file deploy/polab.env -f deploy/compose.yaml \
#       exec server polab token create --role worker   # put it in polab.env as POLAB_TOKEN
#   docker compose --env-file deploy/polab.env -f deploy/compose.yaml up -d --scale worker=4

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: polab
      POSTGRES_DB: polab
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in polab.env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "polab", "-d", "polab"]
      interval: 5s
      timeout: 5s
      retries: 10

  server:
    image: ghcr.io/polab/polab-server:${POLAB_TAG:-latest}
    restart: unless-stopped
    env_file: polab.env
    environment:
      POLAB_DATABASE_URL: postgres://polab:${POSTGRES_PASSWORD}@postgres:5432/polab
      POLAB_BIND: 0.0.0.0:8080
    ports:
      - "${POLAB_PORT:-8080}:8080"
    depends_on:
      postgres:
        condition: service_healthy

  worker:
    image: ghcr.io/polab/polab-worker:${POLAB_TAG:-latest}
    restart: unless-stopped
    env_file: polab.env
    environment:
      POLAB_SERVER: http://server:8080
      POLAB_IMAGE: ghcr.io/polab/polab-worker:${POLAB_TAG:-latest}
    # Long enough for a job to checkpoint and go back to the queue on `docker compose stop`.
    stop_grace_period: 2m
    depends_on:
      server:
        condition: service_healthy

volumes:
  postgres-data:
