# The base: server, learner, actors and the ConfigMap of configs/: copies inside this folder
# (`make k8s-configs` makes them from the repository's configs/; a test keeps them equal), so
# that plain `kubectl kustomize` / `kubectl apply -k` render it.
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
      - configs/cpu.yaml
      - configs/paper.yaml
      - configs/gpu.yaml
images:
  - name: flappy-dist
    newName: flappy-dist
    newTag: cpu
  - name: flappy-dist-server
    newName: flappy-dist-server
    newTag: latest
