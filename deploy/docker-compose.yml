# Regula with PostgreSQL, Prometheus and Grafana.
#
#   cp deploy/.env.example deploy/.env   # then set the passwords (deploy/.env is git-ignored)
#   docker-compose -f deploy/docker-compose.yml up -d --build
#
# Start order: db (healthy) -> migrate (`regula db upgrade`, exits 0) -> regula (`regula run`)
# -> prometheus -> grafana. Ports are published on loopback only.

x-regula-env: &regula-env
  REGULA_DATABASE_URL: "postgresql+psycopg://${POSTGRES_USER:?set POSTGRES_USER in deploy/.env}:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env}@db:5432/${POSTGRES_DB:?set POSTGRES_DB in deploy/.env}"
  REGULA_DATA_DIR: /var/lib/regula
  REGULA_MODEL_DIR: /var/lib/regula/models
  REGULA_SITE_FILE: "${REGULA_SITE_FILE:-/opt/regula-sites/medium-office-chicago.toml}"
  REGULA_ACCELERATED: "${REGULA_ACCELERATED:-false}"
  REGULA_LOG_LEVEL: "${REGULA_LOG_LEVEL:-INFO}"
  REGULA_API_HOST: 0.0.0.0
  REGULA_API_PORT: "8080"

services:
  db:
    image: postgres:16-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: "${POSTGRES_USER:?set POSTGRES_USER in deploy/.env}"
      POSTGRES_PASSWORD: "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in deploy/.env}"
      POSTGRES_DB: "${POSTGRES_DB:?set POSTGRES_DB in deploy/.env}"
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U \"$${POSTGRES_USER}\" -d \"$${POSTGRES_DB}\""]
      interval: 10s
      timeout: 5s
      retries: 10
      start_period: 20s

  # One-shot: apply the Alembic migrations, then exit 0 (regula waits for that).
  migrate:
    image: regula:local
    build: &regula-build
      context: ..
      dockerfile: Dockerfile
      args:
        PIP_EXTRA_INDEX_URL: "${PIP_EXTRA_INDEX_URL:-}"
    command: ["db", "upgrade"]
    environment: *regula-env
    depends_on:
      db:
        condition: service_healthy
    restart: "no"
    healthcheck:
      disable: true

  regula:
    image: regula:local
    build: *regula-build
    command: ["run"]
    restart: unless-stopped
    environment: *regula-env
    volumes:
      - regula-data:/var/lib/regula
      - regula-models:/var/lib/regula/models
    depends_on:
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    ports:
      - "127.0.0.1:${REGULA_HTTP_PORT:-8080}:8080"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=4); sys.exit(0)"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 120s
    stop_grace_period: 60s   # the daemon relinquishes the BMS on shutdown

  prometheus:
    image: prom/prometheus:v2.53.2
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=90d
      - --web.enable-lifecycle
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    depends_on:
      regula:
        condition: service_started
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 30s

  grafana:
    image: grafana/grafana-oss:11.2.2
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: "${GRAFANA_ADMIN_USER:-admin}"
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in deploy/.env}"
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/site-overview.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    depends_on:
      prometheus:
        condition: service_healthy
    ports:
      - "127.0.0.1:${GRAFANA_PORT:-3000}:3000"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 30s

volumes:
  db-data:
  regula-data:
  regula-models:
  prometheus-data:
  grafana-data:
