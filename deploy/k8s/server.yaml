apiVersion: apps/v1
kind: Deployment
metadata:
  name: polab-server
  labels:
    app.kubernetes.io/name: polab-server
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: polab-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: polab-server
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: server
          image: ghcr.io/polab/polab-server:latest
          args: ["serve"]
          env:
            - name: POLAB_BIND
              value: 0.0.0.0:8080
          envFrom:
            - secretRef:
                name: polab-server
          ports:
            - name: http
              containerPort: 8080
          readinessProbe:
            httpGet:
              path: /api/health
              port: http
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /api/health
              port: http
            initialDelaySeconds: 10
            periodSeconds: 15
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              memory: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: polab-server
  labels:
    app.kubernetes.io/name: polab-server
spec:
  selector:
    app.kubernetes.io/name: polab-server
  ports:
    - name: http
      port: 8080
      targetPort: http
