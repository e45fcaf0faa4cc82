# The shared Ray cluster of the nightly fleet learning (KubeRay RayCluster, schema in crds/), and the
# CronJob that submits the night's (site, zone group) jobs to it through the Ray client port.
# The image is Regula's with the `fleet` extra: docker build --build-arg REGULA_EXTRAS='[fleet]'.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: regula-fleet
  namespace: regula
  labels:
    app.kubernetes.io/name: regula-fleet
    app.kubernetes.io/part-of: regula
spec:
  rayVersion: "2.60.0"  # the image's Ray (pyproject: the fleet extra, ray==2.60.0)
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      # The head schedules; training runs on the workers.
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
    template:
      spec:
        automountServiceAccountToken: false
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          runAsGroup: 10001
          fsGroup: 10001
        containers:
          - name: ray-head
            image: regula-fleet:0.1.0
            ports:
              - {name: gcs, containerPort: 6379}
              - {name: dashboard, containerPort: 8265}
              - {name: client, containerPort: 10001}
            resources:
              requests: {cpu: "1", memory: 2Gi}
              limits: {cpu: "2", memory: 4Gi}
            securityContext:
              allowPrivilegeEscalation: false
              capabilities:
                drop: ["ALL"]
  workerGroupSpecs:
    - groupName: train
      replicas: 2
      minReplicas: 0
      maxReplicas: 32
      rayStartParams: {}
      template:
        spec:
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            fsGroup: 10001
          containers:
            - name: ray-worker
              image: regula-fleet:0.1.0
              envFrom:
                - configMapRef:
                    name: regula-config
              env:
                - name: REGULA_DATABASE_URL
                  valueFrom:
                    secretKeyRef:
                      name: regula-postgres
                      key: database-url
              # One retrain job declares 1 CPU and its REGULA_RETRAIN_MEMORY_MB; 4 jobs per worker.
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              securityContext:
                allowPrivilegeEscalation: false
                capabilities:
                  drop: ["ALL"]
              volumeMounts:
                - name: models
                  mountPath: /var/lib/regula/models
          volumes:
            - name: models
              persistentVolumeClaim:
                claimName: regula-models
---
apiVersion: batch/v1
kind: CronJob
metadata:
  name: regula-fleet-retrain
  namespace: regula
  labels:
    app.kubernetes.io/name: regula-fleet-retrain
    app.kubernetes.io/part-of: regula
spec:
  schedule: "0 2 * * *"
  timeZone: "Etc/UTC"
  # One night's run at a time; a run still going at the next schedule is not doubled.
  concurrencyPolicy: Forbid
  startingDeadlineSeconds: 3600
  successfulJobsHistoryLimit: 7
  failedJobsHistoryLimit: 7
  jobTemplate:
    spec:
      # The learning window: 4 hours. A rerun the same night is idempotent (no double promotion).
      activeDeadlineSeconds: 14400
      backoffLimit: 1
      template:
        metadata:
          labels:
            app.kubernetes.io/name: regula-fleet-retrain
            app.kubernetes.io/part-of: regula
        spec:
          restartPolicy: Never
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            fsGroup: 10001
            seccompProfile:
              type: RuntimeDefault
          containers:
            - name: submit
              image: regula-fleet:0.1.0
              args: ["fleet", "retrain", "--address", "ray://regula-fleet-head-svc.regula.svc:10001"]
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
                requests: {cpu: 250m, memory: 512Mi}
                limits: {cpu: "1", memory: 1Gi}
              securityContext:
                allowPrivilegeEscalation: false
                readOnlyRootFilesystem: true
                capabilities:
                  drop: ["ALL"]
              volumeMounts:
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
