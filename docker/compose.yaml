# N replicas of the service behind nginx. Validate: docker compose -f docker/compose.yaml config
# Sizing rule: replicas x DIFFREG_ORT_THREADS <= cores of the host (here 2 x 1 on a 2-core box).
version: "3.8"   # read by docker-compose v1; Compose v2 ignores it
services:
  diffreg:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: diffreg:0.1.0
    command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      DIFFREG_ORT_THREADS: "1"
      DIFFREG_MAX_CONCURRENCY: "1"
      DIFFREG_MAX_UPLOAD_MB: "200"
    deploy:
      replicas: 2
      resources:
        limits:
          cpus: "1.0"
          memory: 3g
    expose:
      - "8000"
    restart: unless-stopped
  proxy:
    image: nginx:1.25-alpine
    depends_on:
      - diffreg
    ports:
      - "127.0.0.1:8000:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    restart: unless-stopped
