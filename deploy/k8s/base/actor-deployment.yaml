# Actors: stateless, any number (`kubectl scale deployment/magail-actor --replicas=N`). Each
# one joins the learner through its Service, runs the simulator with the newest snapshot and
# streams episodes; it retries with backoff while the learner is away (never gives up here:
# Kubernetes decides its lifetime). After training the learner says goodbye and the actors
# exit 0; a Deployment restarts exited containers, so scale it to 0 when training is over.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: magail-actor
  labels:
    app.kubernetes.io/name: magail
    app.kubernetes.io/component: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: magail
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: magail
        app.kubernetes.io/component: actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9091"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 15
      containers:
        - name: actor
          image: magail
          args:
            - actor
            - --learner
            - http://magail-learner:50051
            - --name
            - $(POD_NAME)
            - --metrics-addr
            - 0.0.0.0:9091
            - --lockstep
            - "2"
            - --give-up-after
            - "0"
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: MAGAIL_TOKEN
              valueFrom:
                secretKeyRef:
                  name: magail-auth
                  key: token
          ports:
            - name: metrics
              containerPort: 9091
              protocol: TCP
          # The actor serves no gRPC; its /metrics endpoint answering is its liveness.
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 5
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
