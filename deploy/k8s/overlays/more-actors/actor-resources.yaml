# Strategic-merge patch: the actor container (matched by name) gets two cores.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: magail-actor
spec:
  template:
    spec:
      containers:
        - name: actor
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
