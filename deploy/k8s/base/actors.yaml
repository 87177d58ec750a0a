# Actors: stateless, as many as the learner can use (docs/deploy.md): make k8s-scale ACTORS=64.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: flappy-dist-actor
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: flappy-dist-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flappy-dist-actor
    spec:
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsUser: 1000
      containers:
        - name: actor
          image: flappy-dist
          # No --seed: each pod draws its own (printed in its log).
          command:
            - flappy-dist
            - actor
            - --server=flappy-dist-server:8000
            - --tls-ca=/etc/flappy-dist-secrets/ca.pem
            - --token-file=/etc/flappy-dist-secrets/actor.token
            - --config=/etc/flappy-dist/cpu.yaml
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - name: configs
              mountPath: /etc/flappy-dist
            - name: secrets
              mountPath: /etc/flappy-dist-secrets
              readOnly: true
      volumes:
        - name: configs
          configMap:
            name: flappy-dist-configs
        - name: secrets
          secret:
            secretName: flappy-dist-secrets
