# kubectl apply -k deploy/kubernetes (after making the three Secrets: README, Running on a cluster).
# Point it at your registry with: kustomize edit set image poet-zenoh=REGISTRY/poet-zenoh:0.1.0
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - coordinator.yaml
  - workers.yaml
images:
  - name: poet-zenoh
    newTag: 0.1.0
