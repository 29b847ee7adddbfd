# diffreg service image: the committed ONNX artifacts + the `service` extra (no torch), non-root.
# Build from the repository root:  docker build -f docker/Dockerfile -t diffreg:0.2.0 .
# Another model folder under artifacts/:  --build-arg MODEL=diffreg-pc2pc-X.Y.Z (mode=nonrigid: NONRIGID_MODEL=..., image_to_cloud RGB-only: I2C_MODEL=...)  (the folder is named only here;
# compose, deploy/k8s and the tests take the path from this ARG or from the image's DIFFREG_MODEL_DIR)
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service ./service
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --no-cache-dir --upgrade pip \
 && /opt/venv/bin/pip install --no-cache-dir '.[service]'

FROM python:3.11-slim
ARG MODEL=diffreg-pc2pc-0.2.0
ARG NONRIGID_MODEL=diffreg-nonrigid-0.1.1
ARG I2C_MODEL=diffreg-i2c-0.2.5
RUN useradd --system --uid 10001 --home /app diffreg
WORKDIR /app
COPY --from=build /opt/venv /opt/venv
COPY service ./service
COPY artifacts/${MODEL} ./artifacts/${MODEL}
COPY artifacts/${NONRIGID_MODEL} ./artifacts/${NONRIGID_MODEL}
COPY artifacts/${I2C_MODEL} ./artifacts/${I2C_MODEL}
# COPY keeps the build context's modes: a checkout made under umask 077 would leave the model unreadable to uid 10001.
# Everything stays root-owned (the service never writes under /app; /tmp is its only scratch space).
RUN chmod -R a+rX /app/service /app/artifacts
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    DIFFREG_MODEL_DIR=/app/artifacts/${MODEL} \
    DIFFREG_NONRIGID_MODEL_DIR=/app/artifacts/${NONRIGID_MODEL} \
    DIFFREG_I2C_MODEL_DIR=/app/artifacts/${I2C_MODEL} \
    DIFFREG_ORT_THREADS=2
USER diffreg
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"
# uvicorn drains in-flight requests on SIGTERM (timeout_graceful_shutdown in service/__main__.py); give it time to:
# compose stop_grace_period / k8s terminationGracePeriodSeconds are longer than that.
STOPSIGNAL SIGTERM
# the same command `make serve` runs (tests/test_deploy.py checks they agree)
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
