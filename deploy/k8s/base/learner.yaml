# The learner: one pod, resuming from its checkpoints on a PersistentVolumeClaim.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: flappy-dist-run
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: flappy-dist-learner
spec:
  replicas: 1
  strategy:
    type: Recreate  # never two learners on one run directory
  selector:
    matchLabels:
      app.kubernetes.io/name: flappy-dist-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flappy-dist-learner
    spec:
      terminationGracePeriodSeconds: 60  # SIGTERM: a checkpoint, then exit
      securityContext:
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: learner
          image: flappy-dist
          command:
            - flappy-dist
            - learner
            - --server=flappy-dist-server:8000
            - --tls-ca=/etc/flappy-dist-secrets/ca.pem
            - --token-file=/etc/flappy-dist-secrets/learner.token
            - --config=/etc/flappy-dist/cpu.yaml
            - --run-dir=/data/run
            - --resume
          resources:
            requests: {cpu: "2", memory: 2Gi}
          volumeMounts:
            - name: run
              mountPath: /data/run
            - name: configs
              mountPath: /etc/flappy-dist
            - name: secrets
              mountPath: /etc/flappy-dist-secrets
              readOnly: true
      volumes:
        - name: run
          persistentVolumeClaim:
            claimName: flappy-dist-run
        - name: configs
          configMap:
            name: flappy-dist-configs
        - name: secrets
          secret:
            secretName: flappy-dist-secrets
