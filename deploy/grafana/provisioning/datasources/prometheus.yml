# Grafana datasource provisioning: the compose stack's Prometheus, the default datasource.
# The dashboards pick a Prometheus datasource through their "datasource" variable (this one
# unless the viewer chooses another).
apiVersion: 1

datasources:
  - name: Prometheus
    uid: regula-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 30s          # the scrape interval of deploy/prometheus/prometheus.yml
      httpMethod: POST
