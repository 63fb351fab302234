# The learner: one replica, its run directory (demos, checkpoints, metrics.jsonl, eval.json)
# on a persistent volume, `--resume` always on so a rescheduled pod continues from its newest
# valid checkpoint. After training it keeps serving Status, Evaluate and /metrics for a day
# (`--serve-after-training`), for `magail eval --remote`.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: magail-learner
  labels:
    app.kubernetes.io/name: magail
    app.kubernetes.io/component: learner
spec:
  serviceName: magail-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: magail
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: magail
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9091"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: magail
          args:
            - learner
            - --preset
            - quick
            - --config
            - /etc/magail/magail.toml
            - --run-dir
            - /var/lib/magail/run
            - --listen
            - 0.0.0.0:50051
            - --metrics-addr
            - 0.0.0.0:9091
            - --resume
            - --serve-after-training
            - "86400"
          env:
            - name: MAGAIL_TOKEN
              valueFrom:
                secretKeyRef:
                  name: magail-auth
                  key: token
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9091
              protocol: TCP
          # grpc.health.v1 on the gRPC port. The server-wide status ("") is SERVING as soon
          # as the learner listens; `magail.v1.Learner` itself is SERVING only while
          # training accepts episodes, so it is not what decides readiness or liveness.
          readinessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 2
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: run
              mountPath: /var/lib/magail
            - name: config
              mountPath: /etc/magail
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: magail-config
  volumeClaimTemplates:
    - metadata:
        name: run
        labels:
          app.kubernetes.io/name: magail
          app.kubernetes.io/component: learner
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
