# Example overlay: sixteen actors instead of two, each with more CPU and memory.
#   kubectl apply -k deploy/k8s/overlays/more-actors
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
replicas:
  - name: magail-actor
    count: 16
patches:
  - path: actor-resources.yaml
