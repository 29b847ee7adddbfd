# N replicas of the service behind nginx. Validate: docker-compose -f docker/compose.yaml config
#   (or `docker compose ... config` with Compose v2). Run: docker-compose -f docker/compose.yaml up -d --build
#
# Sizing invariant, per host (tests/test_deploy.py::test_compose_sizing_rule checks it, for a 2-core host):
#   replicas x DIFFREG_MAX_CONCURRENCY x DIFFREG_ORT_THREADS <= host cores
#   DIFFREG_MAX_CONCURRENCY x DIFFREG_ORT_THREADS <= cpus limit of one replica
# Here: 2 replicas x 1 registration at a time x 1 onnxruntime thread = 2 cores. More threads than cores only adds
# contention (every replica's ORT pool spins on the same cores); scale with replicas first, then threads.
# OMP/OpenBLAS threads are pinned to 1 as well: the container sees every host core, not its cpus limit.
#
# The limits are written twice, with the same values: deploy.resources.limits (Compose v2 / the Compose spec) and
# cpus + mem_limit (docker-compose v1 ignores deploy.resources unless run with --compatibility). Compose v2 refuses
# the two if they differ; the test checks they agree.
version: "3.8"   # read by docker-compose v1; Compose v2 ignores it
services:
  diffreg:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: diffreg:0.2.0
    command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      DIFFREG_ORT_THREADS: "1"
      DIFFREG_MAX_CONCURRENCY: "1"
      DIFFREG_MAX_UPLOAD_MB: "200"
      OMP_NUM_THREADS: "1"
      OPENBLAS_NUM_THREADS: "1"
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "1.0"
          memory: 3g
    cpus: 1.0        # = deploy.resources.limits.cpus, for docker-compose v1
    mem_limit: 3g    # = deploy.resources.limits.memory, for docker-compose v1
    # the root filesystem is read-only, as in deploy/k8s; /tmp takes multipart uploads spooled to disk
    read_only: true
    tmpfs:
      - /tmp
    expose:
      - "8000"
    # same probe as the Dockerfile HEALTHCHECK: healthy once the model is loaded (/readyz is 200)
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"]
      interval: 10s
      timeout: 3s
      start_period: 20s
      retries: 3
    # uvicorn drains in-flight requests for up to 30 s after SIGTERM (timeout_graceful_shutdown in
    # service/__main__.py); compose waits this long before SIGKILL
    stop_signal: SIGTERM
    stop_grace_period: 40s
    restart: unless-stopped
  proxy:
    image: nginx:1.25-alpine
    depends_on:
      diffreg:
        condition: service_healthy   # nginx resolves "diffreg" once, at start: start it after the replicas
    ports:
      - "127.0.0.1:8000:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    restart: unless-stopped
