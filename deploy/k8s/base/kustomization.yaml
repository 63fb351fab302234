# Kustomize base of the MA-GAIL training service:
#   kubectl apply -k deploy/k8s/base            (or an overlay, e.g. overlays/more-actors)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - secret.yaml
  - learner-service.yaml
  - learner-statefulset.yaml
  - actor-deployment.yaml
configMapGenerator:
  - name: magail-config
    files:
      - magail.toml
generatorOptions:
  # A fixed name: the learner reads its config once at start, so after changing magail.toml
  # run `kubectl rollout restart statefulset/magail-learner` (it resumes from its checkpoint).
  disableNameSuffixHash: true
images:
  # CHANGE: the registry and tag you pushed the image to (see README, "Run on a cluster").
  - name: magail
    newName: registry.example.com/magail
    newTag: "0.1.0"
