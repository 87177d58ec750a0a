# The replay server: the one stateful process. Its checkpoints live on a PersistentVolumeClaim;
# a restarted pod loads the newest. Tokens and TLS come from the Secret flappy-dist-secrets
# (make deploy-secrets k8s-secrets); probes use the standard grpc.health.v1 service.
apiVersion: v1
kind: Service
metadata:
  name: flappy-dist-server
spec:
  selector:
    app.kubernetes.io/name: flappy-dist-server
  ports:
    - name: grpc
      port: 8000
      targetPort: grpc
    - name: control  # ServerInfo, checkpoints, parameters: never behind insert traffic
      port: 8001
      targetPort: control
    - name: metrics
      port: 9090
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: flappy-dist-server
spec:
  serviceName: flappy-dist-server
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: flappy-dist-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flappy-dist-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
    spec:
      terminationGracePeriodSeconds: 60  # SIGTERM writes a checkpoint
      securityContext:
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: server
          image: flappy-dist-server  # deploy/Dockerfile's server stage: no torch
          command:
            - flappy-dist
            - server
            - --config=/etc/flappy-dist/cpu.yaml
            - --host=0.0.0.0
            - --port=8000
            - --control-port=8001
            - --auth-file=/etc/flappy-dist-secrets/auth.yaml
            - --tls-cert=/etc/flappy-dist-secrets/server.pem
            - --tls-key=/etc/flappy-dist-secrets/server.key
            - --checkpoint-dir=/data/checkpoints
            - --checkpoint-every-seconds=600
            - --metrics-port=9090
          ports:
            - name: grpc
              containerPort: 8000
            - name: control
              containerPort: 8001
            - name: metrics
              containerPort: 9090
          # grpc.health.v1 over TLS (Kubernetes' own gRPC probes speak plaintext only), on the
          # control port: it answers under any insert load, and says NOT_SERVING once the
          # replay port's event loop has not run for 10 s (a hung server)
          readinessProbe:
            exec:
              command: &health
                - flappy-dist
                - health
                - --server=localhost:8001
                - --tls-ca=/etc/flappy-dist-secrets/ca.pem
                - --timeout=3
            periodSeconds: 10
            timeoutSeconds: 5
          livenessProbe:
            exec:
              command: *health
            initialDelaySeconds: 30
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - name: checkpoints
              mountPath: /data/checkpoints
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
            secretName: flappy-dist-secrets  # make deploy-secrets k8s-secrets
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi
