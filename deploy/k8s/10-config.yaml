# Settings shared by every Regula process in the fleet (no secrets here: the store's URL, with its
# password, comes only from the Secret `regula-postgres`, created outside the repo, see deploy/README.md).
apiVersion: v1
kind: ConfigMap
metadata:
  name: regula-config
  namespace: regula
  labels:
    app.kubernetes.io/part-of: regula
data:
  REGULA_LOG_LEVEL: "INFO"
  REGULA_DATA_DIR: "/var/lib/regula"
  REGULA_MODEL_DIR: "/var/lib/regula/models"
  REGULA_API_HOST: "0.0.0.0"
  REGULA_API_PORT: "8080"
  # Monthly partitions kept by `regula db maintain` (0 = keep everything, the default).
  REGULA_STORE_RETENTION_MONTHS: "0"
  # Months of partitions created ahead by `regula db maintain` and the daemon.
  REGULA_STORE_PARTITIONS_AHEAD_MONTHS: "2"
  # `regula fleet retrain`: the sites' TOML files (the image's sites/), matched to the store's sites by name.
  REGULA_FLEET_SITE_DIR: "/opt/regula-sites"
---
# Policy bundles and comfort models: written by the fleet retrain on the Ray workers, read by the
# site daemons (the registry in PostgreSQL stores their paths), so every pod mounts the same volume.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: regula-models
  namespace: regula
  labels:
    app.kubernetes.io/part-of: regula
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
