# The base with its workers scaled on the queue by KEDA (installed in the cluster first:
# https://keda.sh/docs/deploy/), down to zero while it is empty:
#   kubectl apply -k deploy/k8s/keda
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ..
  - scaledobject.yaml
# KEDA owns the workers' replica count: the base's would reset it at every apply.
patches:
  - target:
      kind: Deployment
      name: polab-worker
    patch: |-
      - op: remove
        path: /spec/replicas
