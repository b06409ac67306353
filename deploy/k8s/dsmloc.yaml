# dsmloc on Kubernetes: stateless replicas over a managed PostgreSQL and an S3 bucket.
#   kubectl apply -f deploy/k8s/dsmloc.yaml   (after filling in the Secret)
# Video sequences: set sessionAffinity or, better, route on the X-Sequence-ID header in the ingress
# (see docs/scaling.md); a WebSocket stream is one connection and sticks by itself.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dsmloc-config
  labels: {app.kubernetes.io/name: dsmloc}
data:
  DSMLOC_OBJECT_STORE: s3://dsmloc/scenes
  AWS_ENDPOINT_URL: http://seaweedfs.storage.svc:8333
  AWS_REGION: us-east-1
  DSMLOC_DATA_DIR: /data
  DSMLOC_CACHE_BYTES: "2147483648"
  DSMLOC_ONNX_THREADS: "2"
  DSMLOC_LOCALIZE_CONCURRENCY: "2"
  DSMLOC_DEMO_SCENE: "false"
  DSMLOC_LOG_LEVEL: info
---
apiVersion: v1
kind: Secret
metadata:
  name: dsmloc-secrets
  labels: {app.kubernetes.io/name: dsmloc}
type: Opaque
stringData:
  DSMLOC_DATABASE_URL: postgresql://dsmloc:CHANGE-ME@postgres.storage.svc:5432/dsmloc
  AWS_ACCESS_KEY_ID: CHANGE-ME
  AWS_SECRET_ACCESS_KEY: CHANGE-ME
  DSMLOC_ADMIN_KEYS: CHANGE-ME
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dsmloc
  labels: {app.kubernetes.io/name: dsmloc}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: dsmloc}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dsmloc}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 40
      containers:
        - name: dsmloc
          image: dsmloc:1.0.0
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          envFrom:
            - configMapRef: {name: dsmloc-config}
            - secretRef: {name: dsmloc-secrets}
          resources:
            requests: {cpu: "2", memory: 3Gi}
            limits: {cpu: "2", memory: 6Gi}
          readinessProbe:           # out of the Service while the database cannot be reached
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 4
            failureThreshold: 2
          livenessProbe:            # only the process: a database outage must not restart the pods
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 60
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            failureThreshold: 36
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: cache, mountPath: /data}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: cache             # the frame cache (DSMLOC_CACHE_BYTES) and uploads in flight
          emptyDir: {sizeLimit: 4Gi}
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: dsmloc
  labels: {app.kubernetes.io/name: dsmloc}
spec:
  selector: {app.kubernetes.io/name: dsmloc}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dsmloc
  labels: {app.kubernetes.io/name: dsmloc}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: dsmloc}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
