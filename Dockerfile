# syntax=docker/dockerfile:1
# The serving image: uaq serve with the bundled models; no torch.
#   docker build -t uaq-monitor .
#   docker run --rm -p 8000:8000 -e UAQ_WORKERS=2 uaq-monitor
# Configured by UAQ_* environment variables (see `uaq serve --help` and the README).

# --- build: the wheel (the package and its bundled models) ---------------------------------
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY uaq_monitor ./uaq_monitor
COPY models ./models
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

# --- runtime: a virtualenv with the serving dependencies only ---------------------------------
FROM python:3.11-slim AS runtime
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/uaq/bin:$PATH \
    UAQ_HOST=0.0.0.0 \
    UAQ_PORT=8000 \
    PROMETHEUS_MULTIPROC_DIR=/run/uaq-metrics
COPY --from=build /wheels /wheels
COPY deploy/docker/install-serve.sh /usr/local/bin/install-serve.sh
RUN sh /usr/local/bin/install-serve.sh /opt/uaq /wheels \
    && rm -rf /wheels \
    && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin uaq \
    && mkdir -p /run/uaq-metrics && chown 10001 /run/uaq-metrics
USER 10001
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('UAQ_PORT', '8000') + '/readyz', timeout=2)"]
STOPSIGNAL SIGTERM
CMD ["uaq", "serve"]
