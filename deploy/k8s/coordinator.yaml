# The coordinator: one pod (StatefulSet) that keeps the run on a persistent volume and serves
# it over TLS with credentials and access control (--secure) on port 7447.
#
# Before applying (see deploy/README.md): the Secret physim-secure with the coordinator's files
# of a `factory certs` folder (never ca.key), made with --host physim-coordinator.
apiVersion: v1
kind: ConfigMap
metadata:
  name: physim-config
  labels:
    app.kubernetes.io/part-of: physim-factory
data:
  # The scene configuration (examples/tabletop.toml: built-in objects, no mesh files needed).
  # Mesh files a configuration names must be at the same paths in every worker pod.
  run.toml: |
    name = "tabletop"
    seed = 7
    num_scenes = 1000

    [[objects]]
    builtin = "duck"
    [[objects]]
    builtin = "teddy"
    [[objects]]
    builtin = "mug"
    [[objects]]
    builtin = "lego"
    [[objects]]
    builtin = "jenga"
    [[objects]]
    builtin = "soccerball"
    [[objects]]
    builtin = "random_000"
    [[objects]]
    builtin = "random_001"

    [surface]
    kind = "table"
    size = [0.7, 0.7, 0.05]
    color = [0.55, 0.45, 0.35, 1.0]

    [camera]
    fx = 615.0
    fy = 615.0
    cx = 319.5
    cy = 239.5
    width = 640
    height = 480
    near = 0.05
    far = 3.0

    [cameras]
    look_at = [
      { eye = [0.55, 0.0, 0.55], target = [0.0, 0.0, 0.0] },
      { eye = [0.0, 0.55, 0.55], target = [0.0, 0.0, 0.0] },
      { eye = [-0.55, 0.0, 0.55], target = [0.0, 0.0, 0.0] },
      { eye = [0.0, -0.55, 0.55], target = [0.0, 0.0, 0.0] },
    ]

    [scene]
    objects = [4, 6]
    drop_height_m = 0.08
    drop_region_m = [0.22, 0.22]
    redrops = 3
    min_visible_fraction = 0.1
    min_visible_px = 100

    [lighting]
    enabled = false
---
# Workers connect to tls/physim-coordinator:7447: the coordinator's certificate must name
# physim-coordinator (and physim-coordinator.<namespace>.svc for other namespaces).
apiVersion: v1
kind: Service
metadata:
  name: physim-coordinator
  labels:
    app.kubernetes.io/name: physim-coordinator
    app.kubernetes.io/part-of: physim-factory
spec:
  selector:
    app.kubernetes.io/name: physim-coordinator
  ports:
    - name: zenoh-tls
      port: 7447
      targetPort: zenoh-tls
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: physim-coordinator
  labels:
    app.kubernetes.io/name: physim-coordinator
    app.kubernetes.io/part-of: physim-factory
spec:
  serviceName: physim-coordinator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: physim-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: physim-coordinator
        app.kubernetes.io/part-of: physim-factory
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: coordinator
          image: physim-factory:0.1.0
          # A restarted pod continues the run in /data/runs/<name> (same configuration).
          command:
            - factory
            - coordinator
            - --config
            - /etc/physim/config/run.toml
            - --out
            - /data/runs
            - --listen
            - tls/0.0.0.0:7447
            - --secure
            - /etc/physim/secure
            - --keep-serving
          ports:
            - name: zenoh-tls
              containerPort: 7447
              protocol: TCP
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: runs
              mountPath: /data/runs
            - name: secure
              mountPath: /etc/physim/secure
              readOnly: true
            - name: config
              mountPath: /etc/physim/config
              readOnly: true
            - name: cache
              mountPath: /var/cache/physim
      volumes:
        - name: secure
          secret:
            secretName: physim-secure
            defaultMode: 0440
        - name: config
          configMap:
            name: physim-config
        - name: cache
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: runs
      spec:
        accessModes:
          - ReadWriteOnce
        resources:
          requests:
            storage: 100Gi
