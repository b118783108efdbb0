# The polab base: the server (Deployment + Service) and the workers (Deployment; `replicas` is
# the knob). Secrets come from files beside this one that are never committed:
#   server.env: POLAB_DATABASE_URL=postgres://...
#   worker.env: POLAB_TOKEN=polab_...
# kubectl apply -k deploy/k8s   (or an overlay that sets images, replicas and resources)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: polab
resources:
  - server.yaml
  - worker.yaml
secretGenerator:
  - name: polab-server
    envs:
      - server.env
  - name: polab-worker
    envs:
      - worker.env
images:
  - name: ghcr.io/polab/polab-server
    newTag: latest
  - name: ghcr.io/polab/polab-worker
    newTag: latest
