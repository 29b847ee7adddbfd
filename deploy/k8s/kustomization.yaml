# kubectl apply -k deploy/k8s   (kubectl kustomize deploy/k8s  to see what it applies)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# the image built from docker/Dockerfile; same tag as docker/compose.yaml (tests/test_k8s.py checks it).
# Push it to a registry the cluster pulls from and set newName, e.g. newName: registry.example/diffreg
images:
  - name: diffreg
    newTag: 0.2.0
