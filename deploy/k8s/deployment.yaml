# diffreg API pods. Sizing per pod matches docker/compose.yaml (tests/test_k8s.py checks it):
#   DIFFREG_MAX_CONCURRENCY x DIFFREG_ORT_THREADS <= cpu limit (1 x 1 <= 1 core), memory 3Gi.
# Scale out with replicas (hpa.yaml), not with threads: one ORT thread per core a pod is given.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: diffreg
  labels:
    app.kubernetes.io/name: diffreg
    app.kubernetes.io/component: api
spec:
  replicas: 2            # = hpa.yaml minReplicas; the HPA owns the count once it runs
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: diffreg
      app.kubernetes.io/component: api
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0  # a new pod must pass /readyz before an old one goes
  template:
    metadata:
      labels:
        app.kubernetes.io/name: diffreg
        app.kubernetes.io/component: api
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # > preStop sleep (5 s) + uvicorn's graceful drain (timeout_graceful_shutdown=30 in service/__main__.py)
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001     # the image's `diffreg` user (docker/Dockerfile)
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: diffreg
          image: diffreg       # tag set in kustomization.yaml (images:)
          imagePullPolicy: IfNotPresent
          # the Dockerfile CMD, spelled out (the image has no ENTRYPOINT)
          command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: DIFFREG_ORT_THREADS      # = cpu limit (cores), one registration at a time
              value: "1"
            - name: DIFFREG_MAX_CONCURRENCY
              value: "1"
            - name: DIFFREG_MAX_UPLOAD_MB
              value: "200"
            # numpy/scipy see every node core, not the cgroup limit
            - name: OMP_NUM_THREADS
              value: "1"
            - name: OPENBLAS_NUM_THREADS
              value: "1"
          resources:
            requests:
              cpu: "1"
              memory: 3Gi
              ephemeral-storage: 256Mi
            limits:
              cpu: "1"
              memory: 3Gi
              ephemeral-storage: 2Gi
          # uvicorn binds the port only after the model is loaded: until then probes get "connection refused".
          # startup: up to 2 minutes for the model to load; liveness and readiness start after it passes.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # readiness: serving the loaded model; a failing pod only leaves the Service endpoints
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # liveness: the process answers at all; lenient (60 s), since a big JSON body is parsed on the event loop
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              # keep serving while the endpoint removal reaches kube-proxy/ingress, then SIGTERM drains
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp        # multipart uploads spool to /tmp (Starlette); the root filesystem is read-only
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
