# An Indexed Job: pod K plays shard K/50 of the 500 episodes (episodes K, K+50, ...), seeded
# as one `flappy-dist eval` would seed them, so the merged shards are that one evaluation.
# The checkpoint: the authors' best weights, which ship in the image (the paper extra).
# Change completions and the /50 together; parallelism is how many pods run at once.
apiVersion: batch/v1
kind: Job
metadata:
  name: flappy-dist-eval
spec:
  completionMode: Indexed
  completions: 50
  parallelism: 10
  backoffLimit: 10
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flappy-dist-eval
    spec:
      restartPolicy: Never
      securityContext:
        runAsUser: 1000
      containers:
        - name: eval
          image: flappy-dist
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            - name: PYGAME_HIDE_SUPPORT_PROMPT  # the log is the shard's JSON and nothing else
              value: "1"
          # The paper's mean is 13,157 pipes, ~510,000 steps an episode: about an hour for a
          # pod's 10 on one core (2,300 steps/s with 64 side by side on one core here).
          command:
            - flappy-dist
            - eval
            - --checkpoint=paper:LIDAR_AVG_16steps_15px
            - --episodes=500
            - --score-limit=none
            - --seed=0
            - --shard=$(JOB_COMPLETION_INDEX)/50
            - --json
          resources:
            requests: {cpu: "1", memory: 1Gi}
