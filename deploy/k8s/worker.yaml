apiVersion: apps/v1
kind: Deployment
metadata:
  name: polab-worker
  labels:
    app.kubernetes.io/name: polab-worker
spec:
  # The knob: one job per replica (or set --concurrency in args).
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: polab-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: polab-worker
    spec:
      # On SIGTERM a worker checkpoints its job and hands it back: give it the time.
      terminationGracePeriodSeconds: 300
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: worker
          image: ghcr.io/polab/polab-worker:latest
          env:
            - name: POLAB_SERVER
              value: http://polab-server:8080
            - name: POLAB_IMAGE
              value: ghcr.io/polab/polab-worker:latest
          envFrom:
            - secretRef:
                name: polab-worker
          # The worker serves nothing: it is alive while its process runs, and the server
          # sees it through its leases.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: work
              mountPath: /var/lib/polab/work
      volumes:
        - name: work
          emptyDir: {}
