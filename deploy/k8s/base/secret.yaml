# The shared token actors and evaluators present to the learner (MAGAIL_TOKEN).
# CHANGE the value before applying, e.g.
#   kubectl create secret generic magail-auth --from-literal=token="$(openssl rand -hex 32)" \
#     --dry-run=client -o yaml > deploy/k8s/base/secret.yaml
# Visible ASCII without spaces.
apiVersion: v1
kind: Secret
metadata:
  name: magail-auth
  labels:
    app.kubernetes.io/name: magail
type: Opaque
stringData:
  token: CHANGE-ME-placeholder-token-not-secret
