# kubectl apply -k deploy/k8s        (into the current namespace; add
#                                     `namespace: NAME` here to pin one)
#
# Before applying: replace the placeholders in secret.yaml (or delete it
# from `resources` and create the Secret yourself), set the store in
# configmap.yaml, and point `images` at an image you pushed:
#   docker build -f deploy/Dockerfile -t REGISTRY/tandem:TAG . && docker push REGISTRY/tandem:TAG
#   (cd deploy/k8s && kustomize edit set image tandem=REGISTRY/tandem:TAG)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - secret.yaml
  - configmap.yaml
  - coordinator.yaml
  - workers.yaml
images:
  - name: tandem
    newName: tandem
    newTag: latest
