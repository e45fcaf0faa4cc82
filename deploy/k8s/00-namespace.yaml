# Everything of the fleet lives in one namespace. Apply in order: `kubectl apply -f deploy/k8s/crds/`
# is only needed where the KubeRay operator (which ships this CRD) is not installed yet.
apiVersion: v1
kind: Namespace
metadata:
  name: regula
  labels:
    app.kubernetes.io/part-of: regula
