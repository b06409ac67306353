# syntax=docker/dockerfile:1
# Runtime image: the service, onnxruntime and the committed ONNX files; no PyTorch, no compilers.

FROM python:3.11-slim AS build
WORKDIR /src
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY pyproject.toml README.md ./
COPY service ./service
COPY pipeline ./pipeline
COPY scene_store ./scene_store
COPY scenegen ./scenegen
COPY model_export ./model_export
COPY evaluation ./evaluation
# the cluster extra (PostgreSQL + S3 clients): one image for the embedded and the cluster store
# (the project's own extra: its bounds live in pyproject.toml, not pinned twice here)
# hadolint ignore=DL3013
RUN pip install ".[cluster]"

FROM python:3.11-slim
RUN useradd --create-home --uid 10001 --user-group dsmloc \
    && mkdir -p /data && chown dsmloc:dsmloc /data
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    DSMLOC_DATA_DIR=/data \
    DSMLOC_HOST=0.0.0.0 \
    DSMLOC_PORT=8000 \
    PYTHONUNBUFFERED=1
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('DSMLOC_PORT', '8000'), timeout=4)"]
CMD ["dsmloc", "serve"]
