# REPLACE every value before applying. Keep real values out of git: e.g.
#   kubectl create secret generic tandem-secrets \
#     --from-literal=TANDEM_TOKEN="$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')" \
#     --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=...
# and drop secret.yaml from kustomization.yaml.
apiVersion: v1
kind: Secret
metadata:
  name: tandem-secrets
  labels:
    app.kubernetes.io/name: tandem
    app.kubernetes.io/part-of: tandem
type: Opaque
stringData:
  # Shared by the coordinator and every worker; a worker with another token
  # is rejected.
  TANDEM_TOKEN: REPLACE-ME-with-a-long-random-token
  # Object store credentials, for the coordinator (writes the store) and the
  # workers (read the job's blobs from the store the coordinator names).
  AWS_ACCESS_KEY_ID: REPLACE-ME-access-key-id
  AWS_SECRET_ACCESS_KEY: REPLACE-ME-secret-access-key
