# ClusterIP in front of the ready pods (readinessProbe /readyz decides who is an endpoint).
apiVersion: v1
kind: Service
metadata:
  name: diffreg
  labels:
    app.kubernetes.io/name: diffreg
    app.kubernetes.io/component: api
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: diffreg
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
