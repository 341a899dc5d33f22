# Actors: a StatefulSet, so that pod dvac-actor-<k> always runs as actor id k+1 (a restarted pod
# re-registers as a new run of the same id). Across hosts they stream over gRPC.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dvac-actor
  labels: {app: dvac-actor}
spec:
  serviceName: dvac-actor
  replicas: 4
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app: dvac-actor}
  template:
    metadata:
      labels: {app: dvac-actor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9200"
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: actor
          image: dvac-rs:latest
          command: ["sh", "-c"]
          args:
            - >-
              exec dvac-actor run
              --learner http://dvac-learner:50051
              --actor-id $(( ${HOSTNAME##*-} + 1 ))
              --transport grpc
              --metrics-addr 0.0.0.0:9200
              --auth-token-file /etc/dvac-auth/token
          ports:
            - {name: metrics, containerPort: 9200}
          livenessProbe:
            httpGet: {path: /healthz, port: metrics}
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: auth, mountPath: /etc/dvac-auth, readOnly: true}
      volumes:
        - name: auth
          secret: {secretName: dvac-auth}
---
apiVersion: v1
kind: Service
metadata:
  name: dvac-actor
spec:
  clusterIP: None
  selector: {app: dvac-actor}
  ports:
    - {name: metrics, port: 9200}
