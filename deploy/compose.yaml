# Tandem on one machine: MinIO as the policy store, one coordinator, N workers.
#
#   docker compose -f deploy/compose.yaml up --build --scale worker=4
#   docker compose -f deploy/compose.yaml run --rm coordinator \
#     tandem policy list --store s3://tandem/policies
#
# Every value below with a `${NAME:-default}` can be set from the shell or an
# `.env` file next to this one. CHANGE TANDEM_TOKEN (and the MinIO
# credentials) for anything but a local trial: workers with another token are
# rejected, and anyone who can reach port 7070 with this default is not.
#
# A restart of the coordinator continues the job (`--resume-if-exists`):
# every committed step and checkpointed task lives in the store volume.
# `docker compose down -v` deletes the store (and with it the job).

name: tandem

x-tandem-image: &tandem-image
  image: ${TANDEM_IMAGE:-tandem:local}
  build:
    context: ..
    dockerfile: deploy/Dockerfile

x-tandem-env: &tandem-env
  TANDEM_TOKEN: ${TANDEM_TOKEN:-change-me-local-trial-token}
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-tandem}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-change-me-minio-secret}
  AWS_REGION: us-east-1
  AWS_ENDPOINT_URL: http://store:9000
  AWS_ALLOW_HTTP: "true"

services:
  store:
    image: minio/minio:latest
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-tandem}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-change-me-minio-secret}
    ports:
      - "127.0.0.1:9001:9001" # MinIO console, local only
    volumes:
      - store-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  store-init:
    image: minio/mc:latest
    depends_on:
      store:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-tandem}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-change-me-minio-secret}
    entrypoint: ["/bin/sh", "-c"]
    # `$$` leaves the variables to the container's shell.
    command:
      - mc alias set local http://store:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD"
        && mc mb --ignore-existing local/tandem
    restart: "no"

  coordinator:
    <<: *tandem-image
    command:
      - tandem
      - train
      - --preset
      - quick
      - --job
      - quick
      - --store
      - s3://tandem/policies
      - --workers
      - "0"
      - --listen
      - 0.0.0.0:7070
      - --resume-if-exists
      - --log-json
    environment: *tandem-env
    depends_on:
      store-init:
        condition: service_completed_successfully
    ports:
      # Local only, for `tandem status --coordinator http://localhost:7070`;
      # publish on all interfaces (and change the token) for remote workers.
      - "127.0.0.1:7070:7070"
    healthcheck:
      # The runtime image has bash but no nc/curl: a TCP connect is enough.
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/7070"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 120s
    # Exits 0 when the job is complete (then stays down); a crash restarts
    # it and the job resumes from the store.
    restart: on-failure
    stop_grace_period: 30s

  worker:
    <<: *tandem-image
    command:
      - tandem-worker
      - --coordinator
      - http://coordinator:7070
      - --threads
      - "2"
      - --log-json
    # Workers read the job's inputs and policy blobs from the store the
    # coordinator names, so they need the same store settings.
    environment: *tandem-env
    depends_on:
      coordinator:
        condition: service_healthy
    # No container_name and no host ports, so `--scale worker=N` works.
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "2" # keep equal to --threads
    # Exits 0 when the job is complete; on SIGTERM it finishes or hands back
    # its lease, so give it time to do so.
    restart: on-failure
    stop_grace_period: 120s

volumes:
  store-data:
