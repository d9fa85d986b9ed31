# The coordinator runs as a Job, not a Deployment: a training run ends, and
# the coordinator exits 0 when the policy is committed. A Deployment
# (restartPolicy Always) would start it again forever; a Job records the run
# as complete. restartPolicy OnFailure restarts a crashed container in place,
# and the Job controller makes a new pod if the node is lost; either way
# `--resume-if-exists` continues from the last committed store state.
# podReplacementPolicy Failed: a replacement pod starts only once the old
# one has fully terminated, so two coordinators never run the job at once.
#
# A Job's pod template is immutable: to change the args or the image, or to
# run again, `kubectl delete job tandem-coordinator` and apply again (the
# store keeps the progress; a complete job is not retrained).
apiVersion: batch/v1
kind: Job
metadata:
  name: tandem-coordinator
  labels:
    app.kubernetes.io/name: tandem
    app.kubernetes.io/component: coordinator
    app.kubernetes.io/part-of: tandem
spec:
  backoffLimit: 10
  podReplacementPolicy: Failed
  template:
    metadata:
      labels:
        app.kubernetes.io/name: tandem
        app.kubernetes.io/component: coordinator
        app.kubernetes.io/part-of: tandem
    spec:
      restartPolicy: OnFailure
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: tandem
          imagePullPolicy: IfNotPresent
          command: ["tandem"]
          args:
            - train
            - --preset
            - $(TANDEM_PRESET)
            - --job
            - $(TANDEM_JOB)
            - --store
            - $(TANDEM_STORE)
            - --workers
            - "0"
            - --listen
            - 0.0.0.0:7070
            - --resume-if-exists
            - --log-json
          envFrom:
            - configMapRef:
                name: tandem-config
            - secretRef:
                name: tandem-secrets
          ports:
            - name: grpc
              containerPort: 7070
              protocol: TCP
          # gRPC over HTTP/2 on 7070: a TCP connect says the server is up.
          readinessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 5
            failureThreshold: 3
          # The kernel accepts on the listening socket even while the
          # coordinator is busy, so this restarts only a coordinator whose
          # server is gone.
          livenessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 20
            failureThreshold: 6
          # Up to 10 minutes to load or build the job's inputs before the
          # server listens; liveness starts after this succeeds.
          startupProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 5
            failureThreshold: 120
          # The coordinator plans, validates and commits; the CPU work is on
          # the workers. Raise memory for the paper preset.
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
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
---
apiVersion: v1
kind: Service
metadata:
  name: tandem-coordinator
  labels:
    app.kubernetes.io/name: tandem
    app.kubernetes.io/component: coordinator
    app.kubernetes.io/part-of: tandem
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: tandem
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 7070
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
