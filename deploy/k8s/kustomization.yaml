# kubectl kustomize --load-restrictor LoadRestrictionsNone deploy/k8s   (make k8s-render)
# The ConfigMap is made from the repository's configs/, outside this folder: hence the flag.
# This is the base (base/); overlays/gpu puts the learner on a GPU.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
