# syntax=docker/dockerfile:1
# Regula: small runtime image (no compilers), non-root, EnergyPlus runtime needs included.
# The EnergyPlus library needs glibc >= 2.34 (bookworm has 2.36) and libgomp1.

# The base of both stages. Default: the official image. Where no image registry is reachable, a
# Debian bookworm root filesystem with python3, python3-venv, python-is-python3, libgomp1 and
# ca-certificates does (docs/container.md builds one with mmdebstrap): --build-arg BASE_IMAGE=...
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
# Set to a CPU-only PyTorch index to keep the image small (the default index serves CUDA builds).
ARG PIP_EXTRA_INDEX_URL=""
# Optional extras, e.g. '[fleet]' for the Ray image of the fleet learning (deploy/k8s/).
ARG REGULA_EXTRAS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/regula
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service ./service
COPY adapters ./adapters
COPY policies ./policies
COPY migrations ./migrations
COPY sites ./sites
RUN /opt/regula/bin/pip install --upgrade pip && /opt/regula/bin/pip install "/src${REGULA_EXTRAS}"

FROM ${BASE_IMAGE} AS runtime
LABEL org.opencontainers.image.title="regula" \
      org.opencontainers.image.description="Supervisory HVAC control: offline-RL policies behind a safety guard"
RUN apt-get update && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 regula \
    && useradd --system --uid 10001 --gid regula --home-dir /var/lib/regula --create-home regula \
    && install -d -o regula -g regula -m 0750 /var/lib/regula/models
COPY --from=build /opt/regula /opt/regula
COPY sites /opt/regula-sites
ENV PATH=/opt/regula/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    REGULA_DATA_DIR=/var/lib/regula \
    REGULA_MODEL_DIR=/var/lib/regula/models \
    REGULA_SITE_FILE=/opt/regula-sites/medium-office-chicago.toml \
    REGULA_API_HOST=0.0.0.0 \
    REGULA_API_PORT=8080
USER regula:regula
WORKDIR /var/lib/regula
# The data dir (SQLite store, spool) and the models dir (comfort model, policy bundles): both are
# created owned by regula so that fresh named volumes mounted there are writable.
VOLUME ["/var/lib/regula", "/var/lib/regula/models"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
  CMD ["python", "-c", "import os,urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('REGULA_API_PORT','8080'), timeout=4); sys.exit(0)"]
ENTRYPOINT ["regula"]
CMD ["run"]
