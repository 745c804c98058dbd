# kubectl apply -k deploy/k8s  (add `namespace: NAME` here to place everything in one namespace)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - coordinator.yaml
  - workers.yaml
