# The learner: one replica (it owns the checkpoint directory; Recreate so two never share it),
# resumes from the volume after a restart. Listening beyond loopback requires the token.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: dvac-checkpoints
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dvac-learner
  labels: {app: dvac-learner}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: dvac-learner}
  template:
    metadata:
      labels: {app: dvac-learner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      terminationGracePeriodSeconds: 60   # the final checkpoint is written on SIGTERM
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: learner
          image: dvac-rs:latest
          args:
            - serve
            - --config=/etc/dvac/learner.toml
            - --grpc-addr=0.0.0.0:50051
            - --metrics-addr=0.0.0.0:9100
            - --checkpoint-dir=/var/lib/dvac/checkpoints
            - --auth-token-file=/etc/dvac-auth/token
            - --env-steps=0
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          readinessProbe:
            grpc: {port: 50051, service: dvac.v1.Learner}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: metrics}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/dvac}
            - {name: auth, mountPath: /etc/dvac-auth, readOnly: true}
            - {name: checkpoints, mountPath: /var/lib/dvac/checkpoints}
      volumes:
        - name: config
          configMap: {name: dvac-config}
        - name: auth
          secret: {secretName: dvac-auth}
        - name: checkpoints
          persistentVolumeClaim: {claimName: dvac-checkpoints}
---
apiVersion: v1
kind: Service
metadata:
  name: dvac-learner
  labels: {app: dvac-learner}
spec:
  selector: {app: dvac-learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9100, targetPort: metrics}
