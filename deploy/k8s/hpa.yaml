# CPU utilisation is relative to the pod's cpu request (1 core): one busy registration ~ 100%.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: diffreg
  labels:
    app.kubernetes.io/name: diffreg
    app.kubernetes.io/component: api
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: diffreg
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
