# Workers: a Deployment, scaled at will while the job runs:
#   kubectl scale deployment tandem-worker --replicas=8
# Not a Job with parallelism: a worker that exits 0 after handing back its
# lease on SIGTERM (a scale-down, a node drain) would count as a completion,
# and a work-queue Job then starts no more pods. A worker exits 0 once the
# training job is complete; scale to 0 (or `kubectl delete -k deploy/k8s`)
# when the coordinator Job has completed, or the Deployment keeps
# restarting workers that find no coordinator.
#
# No probes: a worker serves no port, and a stuck worker needs no liveness
# check, since one that stops heartbeating loses its leases and the
# coordinator leases the tasks to another worker.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tandem-worker
  labels:
    app.kubernetes.io/name: tandem
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: tandem
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: tandem
      app.kubernetes.io/component: worker
  # A rollout may replace every worker at once: leases handed back are
  # re-leased, nothing is lost.
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 100%
      maxSurge: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: tandem
        app.kubernetes.io/component: worker
        app.kubernetes.io/part-of: tandem
    spec:
      # On SIGTERM a worker finishes its lease or hands it back; a lease of
      # the paper preset can take a minute or two.
      terminationGracePeriodSeconds: 120
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: tandem
          imagePullPolicy: IfNotPresent
          command: ["tandem-worker"]
          args:
            - --coordinator
            - http://tandem-coordinator:7070
            - --threads
            - $(TANDEM_THREADS)
            - --log-json
          envFrom:
            - configMapRef:
                name: tandem-config
            - secretRef:
                name: tandem-secrets
          env:
            # One rayon thread per CPU of the limit (rounded up), so that
            # --threads always matches resources.limits.cpu.
            - name: TANDEM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: limits.cpu
                  divisor: "1"
          # requests == limits: Guaranteed QoS, whole CPUs (static CPU
          # manager policy can pin them). Memory grows with the preset.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: work
              mountPath: /var/lib/tandem
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: work
          emptyDir: {}
        - name: tmp
          emptyDir: {}
