# One site's daemon (copy per site: the name, the `regula.io/site` label and REGULA_SITE_FILE).
# A StatefulSet with one replica, not a Deployment: a rolling update of a StatefulSet stops the old
# pod before it starts the new one, so two daemons never write setpoints to the same BMS at once;
# and each pod keeps its own volume (the spool, which holds every tick while the store is down).
apiVersion: v1
kind: Service
metadata:
  name: regula-site-medium-office-chicago
  namespace: regula
  labels:
    app.kubernetes.io/name: regula-daemon
    app.kubernetes.io/part-of: regula
    regula.io/site: medium-office-chicago
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: regula-daemon
    regula.io/site: medium-office-chicago
  ports:
    - name: http
      port: 8080
      targetPort: http
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: regula-site-medium-office-chicago
  namespace: regula
  labels:
    app.kubernetes.io/name: regula-daemon
    app.kubernetes.io/part-of: regula
    regula.io/site: medium-office-chicago
spec:
  serviceName: regula-site-medium-office-chicago
  replicas: 1
  podManagementPolicy: OrderedReady
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: regula-daemon
      regula.io/site: medium-office-chicago
  template:
    metadata:
      labels:
        app.kubernetes.io/name: regula-daemon
        app.kubernetes.io/part-of: regula
        regula.io/site: medium-office-chicago
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: "/metrics"
    spec:
      automountServiceAccountToken: false
      # The daemon relinquishes its zones to the BMS on SIGTERM; give it time to.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: regula
          image: regula:0.1.0
          args: ["run"]
          ports:
            - name: http
              containerPort: 8080
          envFrom:
            - configMapRef:
                name: regula-config
          env:
            - name: REGULA_SITE_FILE
              value: /opt/regula-sites/medium-office-chicago.toml
            # The nightly learning runs on the Ray cluster (the CronJob regula-fleet-retrain).
            - name: REGULA_RETRAIN_ENABLED
              value: "false"
            - name: REGULA_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: regula-postgres
                  key: database-url
          # /healthz: the process answers (restart it if not). /readyz: the store answers and ticks
          # run; a store outage takes the pod out of the Service but never restarts it (the daemon
          # keeps controlling and spools).
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 30
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 2
          resources:
            requests: {cpu: "1", memory: 1536Mi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/regula
            - name: models
              mountPath: /var/lib/regula/models
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: regula-models
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            # REGULA_SPOOL_MAX_BYTES is 512 MiB by default; room for it and the logs.
            storage: 2Gi
