# Stateless workers: scale with `kubectl scale deployment/physim-worker --replicas=N`.
# Before applying (see deploy/README.md): the Secret physim-worker (clients/worker.json5 and
# ca.crt of the `factory certs` folder) and, for GPU workers, physim-trainer
# (clients/trainer.json5 and ca.crt). The client configs name the CA by the absolute path the
# folder had when `factory certs` wrote it, so make it as /etc/physim/secure.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: physim-worker
  labels:
    app.kubernetes.io/name: physim-worker
    app.kubernetes.io/part-of: physim-factory
spec:
  replicas: 8
  selector:
    matchLabels:
      app.kubernetes.io/name: physim-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: physim-worker
        app.kubernetes.io/part-of: physim-factory
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # SIGTERM: the worker finishes or gives back its jobs, then exits.
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker
          image: physim-factory:0.1.0
          command:
            - factory
            - worker
            - --connect
            - tls/physim-coordinator:7447
            - --zenoh-config
            - /etc/physim/client/worker.json5
            - --kinds
            - simulate,render
            - -n
            - "1"
            - --id
            - $(POD_NAME)
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 3Gi
          volumeMounts:
            - name: client
              mountPath: /etc/physim/client
              readOnly: true
            - name: ca
              mountPath: /etc/physim/secure
              readOnly: true
            - name: cache
              mountPath: /var/cache/physim
      volumes:
        - name: client
          secret:
            secretName: physim-worker
            defaultMode: 0440
            items:
              - key: worker.json5
                path: worker.json5
        - name: ca
          secret:
            secretName: physim-worker
            items:
              - key: ca.crt
                path: ca.crt
        - name: cache
          emptyDir: {}
---
# GPU workers: EGL rendering on the GPU and detector training. Train jobs read the run through
# the coordinator's store API, so they log in as `trainer` (roles worker+reader), not `worker`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: physim-gpu-worker
  labels:
    app.kubernetes.io/name: physim-gpu-worker
    app.kubernetes.io/part-of: physim-factory
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: physim-gpu-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: physim-gpu-worker
        app.kubernetes.io/part-of: physim-factory
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 120
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: worker
          image: physim-factory:0.1.0
          command:
            - factory
            - worker
            - --connect
            - tls/physim-coordinator:7447
            - --zenoh-config
            - /etc/physim/client/trainer.json5
            - --kinds
            - render,train
            - -n
            - "1"
            - --id
            - $(POD_NAME)
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            # graphics: the driver's EGL library for pybullet's EGL renderer
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: compute,utility,graphics
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          volumeMounts:
            - name: client
              mountPath: /etc/physim/client
              readOnly: true
            - name: ca
              mountPath: /etc/physim/secure
              readOnly: true
            - name: cache
              mountPath: /var/cache/physim
            # DataLoader worker processes share batches through /dev/shm (64 MiB by default)
            - name: shm
              mountPath: /dev/shm
      volumes:
        - name: client
          secret:
            secretName: physim-trainer
            defaultMode: 0440
            items:
              - key: trainer.json5
                path: trainer.json5
        - name: ca
          secret:
            secretName: physim-trainer
            items:
              - key: ca.crt
                path: ca.crt
        - name: cache
          emptyDir: {}
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 4Gi
