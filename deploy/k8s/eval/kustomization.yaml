# The paper's evaluation on a cluster: 500 uncapped greedy episodes in 50 shards, 10 pods at
# a time (docs/analysis.md). Not part of the stack in ../: started on its own, when wanted:
#   make k8s-eval                  (kubectl apply -k deploy/k8s/eval)
# Each pod prints its shard's result as one JSON line, its whole log; once the Job is complete
# (kubectl wait --for=condition=complete job/flappy-dist-eval --timeout=24h), merge them:
#   for pod in $(kubectl get pods -l job-name=flappy-dist-eval \
#       --field-selector=status.phase=Succeeded -o name); do kubectl logs "$pod"; done > shards.jsonl
#   flappy-dist analyze --eval shards.jsonl --out analysis/
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: flappy-dist
resources:
  - job.yaml
images:
  - name: flappy-dist
    newName: flappy-dist
    newTag: cpu
