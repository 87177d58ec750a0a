# The base: server, learner, actors and the ConfigMap of configs/ (rendered through ../).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: flappy-dist
resources:
  - server.yaml
  - learner.yaml
  - actors.yaml
configMapGenerator:
  - name: flappy-dist-configs
    files:
      - ../../../configs/cpu.yaml
      - ../../../configs/paper.yaml
      - ../../../configs/gpu.yaml
images:
  - name: flappy-dist
    newName: flappy-dist
    newTag: cpu
