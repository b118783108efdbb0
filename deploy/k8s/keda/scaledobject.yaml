# Workers scaled on the queue by KEDA (https://keda.sh): one replica per job that is queued or
# running, at most maxReplicaCount, and none while the queue is empty. KEDA's PostgreSQL scaler
# asks the server's database; a worker whose pod is scaled away checkpoints its job and hands it
# back (the grace period in ../worker.yaml), and any other worker resumes it from the artifact
# store.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: polab-worker
spec:
  scaleTargetRef:
    name: polab-worker
  minReplicaCount: 0
  maxReplicaCount: 20
  pollingInterval: 15
  # Ten minutes with no job before the last replica goes: a short gap between experiments
  # keeps its workers.
  cooldownPeriod: 600
  triggers:
    - type: postgresql
      metadata:
        # Runs started outside the queue (external) are never claimed: they need no worker.
        query: >-
          SELECT COUNT(*) FROM jobs
          WHERE state IN ('queued', 'running') AND external = 0
        targetQueryValue: "1"
        activationTargetQueryValue: "0"
      authenticationRef:
        name: polab-database
---
# The database's address, from the server's secret (POLAB_DATABASE_URL, ../server.env).
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: polab-database
spec:
  secretTargetRef:
    - parameter: connection
      name: polab-server
      key: POLAB_DATABASE_URL
