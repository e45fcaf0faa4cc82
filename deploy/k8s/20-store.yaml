# The shared PostgreSQL store: schema upgrade once per release, partition upkeep every night.
apiVersion: batch/v1
kind: Job
metadata:
  name: regula-db-upgrade
  namespace: regula
  labels:
    app.kubernetes.io/name: regula-db-upgrade
    app.kubernetes.io/part-of: regula
spec:
  backoffLimit: 3
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: regula-db-upgrade
        app.kubernetes.io/part-of: regula
    spec:
      restartPolicy: OnFailure
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: migrate
          image: regula:0.1.0
          args: ["db", "upgrade"]
          envFrom:
            - configMapRef:
                name: regula-config
          env:
            - name: REGULA_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: regula-postgres
                  key: database-url
          resources:
            requests: {cpu: 100m, memory: 256Mi}
            limits: {cpu: "1", memory: 512Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
---
# Partitions ahead of time (every site, the coming months) and retention (drops whole monthly
# partitions older than REGULA_STORE_RETENTION_MONTHS, printing what it dropped).
apiVersion: batch/v1
kind: CronJob
metadata:
  name: regula-db-maintain
  namespace: regula
  labels:
    app.kubernetes.io/name: regula-db-maintain
    app.kubernetes.io/part-of: regula
spec:
  schedule: "30 0 * * *"
  timeZone: "Etc/UTC"
  concurrencyPolicy: Forbid
  startingDeadlineSeconds: 3600
  successfulJobsHistoryLimit: 3
  failedJobsHistoryLimit: 3
  jobTemplate:
    spec:
      backoffLimit: 2
      activeDeadlineSeconds: 1800
      template:
        metadata:
          labels:
            app.kubernetes.io/name: regula-db-maintain
            app.kubernetes.io/part-of: regula
        spec:
          restartPolicy: OnFailure
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            seccompProfile:
              type: RuntimeDefault
          containers:
            - name: maintain
              image: regula:0.1.0
              args: ["db", "maintain"]
              envFrom:
                - configMapRef:
                    name: regula-config
              env:
                - name: REGULA_DATABASE_URL
                  valueFrom:
                    secretKeyRef:
                      name: regula-postgres
                      key: database-url
              resources:
                requests: {cpu: 100m, memory: 256Mi}
                limits: {cpu: "1", memory: 512Mi}
              securityContext:
                allowPrivilegeEscalation: false
                readOnlyRootFilesystem: true
                capabilities:
                  drop: ["ALL"]
