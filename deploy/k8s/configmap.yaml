# Job and store settings, read by the coordinator's args ($(VAR)) and, for
# the AWS_* keys, by the S3 client of the coordinator and of every worker
# (a worker opens the store URL the coordinator names).
apiVersion: v1
kind: ConfigMap
metadata:
  name: tandem-config
  labels:
    app.kubernetes.io/name: tandem
    app.kubernetes.io/part-of: tandem
data:
  # `tandem train --job` and `--preset` (quick | paper).
  TANDEM_JOB: quick
  TANDEM_PRESET: quick
  # s3://BUCKET/PREFIX; the bucket must exist.
  TANDEM_STORE: s3://tandem/policies
  AWS_REGION: us-east-1
  # For an in-cluster MinIO (or any S3-compatible server). For AWS S3 itself
  # delete AWS_ENDPOINT_URL and AWS_ALLOW_HTTP.
  AWS_ENDPOINT_URL: http://minio:9000
  AWS_ALLOW_HTTP: "true"
