# The replay server: the one stateful process. Its checkpoints live on a PersistentVolumeClaim;
# a restarted pod loads the newest. Probes use the standard grpc.health.v1 service.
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
          image: flappy-dist
          command:
            - flappy-dist
            - server
            - --config=/etc/flappy-dist/cpu.yaml
            - --host=0.0.0.0
            - --port=8000
            - --checkpoint-dir=/data/checkpoints
            - --checkpoint-every=600
            - --metrics-port=9090
          ports:
            - name: grpc
              containerPort: 8000
            - name: metrics
              containerPort: 9090
          readinessProbe:
            grpc:
              port: 8000
              service: flappy_dist.v1.Replay
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 8000
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}
          volumeMounts:
            - name: checkpoints
              mountPath: /data/checkpoints
            - name: configs
              mountPath: /etc/flappy-dist
      volumes:
        - name: configs
          configMap:
            name: flappy-dist-configs
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi
