# The base with the learner on a GPU node: the CUDA image (deploy/Dockerfile with
# TORCH_INDEX_URL of a CUDA build), one nvidia.com/gpu, --device cuda.
#   kubectl kustomize deploy/k8s/overlays/gpu   (kubectl apply -k deploy/k8s/overlays/gpu)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target:
      kind: Deployment
      name: flappy-dist-learner
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/image
        value: flappy-dist:cuda
      - op: add
        path: /spec/template/spec/containers/0/command/-
        value: --device=cuda
      - op: add
        path: /spec/template/spec/containers/0/resources/limits
        value:
          nvidia.com/gpu: 1
      - op: add
        path: /spec/template/spec/tolerations
        value:
          - key: nvidia.com/gpu
            operator: Exists
            effect: NoSchedule
