# kubectl kustomize deploy/k8s   (make k8s-render); kubectl apply -k deploy/k8s
# This is the base (base/); overlays/gpu puts the learner on a GPU.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
