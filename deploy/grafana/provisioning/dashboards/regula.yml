# Grafana dashboard provisioning: the JSON files of deploy/grafana/dashboards, mounted read-only
# at /etc/grafana/dashboards by deploy/docker-compose.yml, in a "Regula" folder.
apiVersion: 1

providers:
  - name: regula
    orgId: 1
    folder: Regula
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
