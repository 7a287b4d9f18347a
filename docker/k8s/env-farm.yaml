# A remote env farm: a StatefulSet of env servers behind a headless Service. The agent resolves
# the service name to the addresses of the ready pods and opens one session on each:
#   cp3er train --task dmc/cheetah_run --servers cp3er-env.default.svc.cluster.local:50051
# A StatefulSet gives every pod a stable DNS name (cp3er-env-0.cp3er-env.default.svc...), so a
# pod that restarts (with a new IP) is found again under the same name; pods that are not ready
# (starting, or at their budget) are left out of the Service's DNS answers until they are.
# The servers use TLS and a shared token from the Secret `cp3er-env-tls`
# (kubectl create secret generic cp3er-env-tls --from-file=tls.crt --from-file=tls.key --from-file=token).
# The certificate must name cp3er-env.default.svc.cluster.local and
# *.cp3er-env.default.svc.cluster.local (subjectAltName): the agent and the probes verify it.
#
# Probes: Kubernetes' built-in gRPC probe sends no credentials and speaks no TLS, so with TLS on
# the probes are exec probes running `cp3er-env-server probe` in the container (it speaks TLS
# to 127.0.0.1 and checks the certificate against the name above). The health service needs no
# token. Readiness (`--check ready`) is NOT_SERVING when the server cannot render or is at its
# budget (--max-sessions, --max-envs, memory); liveness (`--check live`) only asks that the
# process answers. Without TLS (a private network, --insecure) use the built-in probes:
#   readinessProbe: { grpc: { port: 50051, service: cp3er.env.v1.EnvService } }
#   livenessProbe:  { grpc: { port: 50051 } }
apiVersion: v1
kind: Service
metadata:
  name: cp3er-env
  labels: { app: cp3er-env }
spec:
  clusterIP: None
  selector: { app: cp3er-env }
  ports:
    - { name: grpc, port: 50051, targetPort: 50051 }
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: cp3er-env
spec:
  serviceName: cp3er-env
  replicas: 8
  # Pods are independent: start and replace them all at once, not one by one.
  podManagementPolicy: Parallel
  selector:
    matchLabels: { app: cp3er-env }
  template:
    metadata:
      labels: { app: cp3er-env }
    spec:
      # The server drains for --drain-seconds (10) after SIGTERM.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: env-server
          image: cp3er-env-server
          args: ["--listen", "0.0.0.0", "--port", "50051", "--tls-cert", "/etc/cp3er/tls.crt",
                 "--tls-key", "/etc/cp3er/tls.key", "--token-file", "/etc/cp3er/token",
                 "--max-sessions", "4", "--max-envs", "16", "--idle-timeout", "600"]
          env:
            # the spec/cost cache and Mesa's shader cache, on the writable volume
            - { name: XDG_CACHE_HOME, value: /cache }
          ports:
            - { containerPort: 50051, name: grpc }
          startupProbe:
            exec:
              command: ["cp3er-env-server", "probe", "--address", "127.0.0.1:50051",
                        "--check", "live", "--tls-ca", "/etc/cp3er/tls.crt",
                        "--tls-server-name", "cp3er-env.default.svc.cluster.local"]
            periodSeconds: 5
            timeoutSeconds: 8
            failureThreshold: 36
          readinessProbe:
            exec:
              command: ["cp3er-env-server", "probe", "--address", "127.0.0.1:50051",
                        "--check", "ready", "--tls-ca", "/etc/cp3er/tls.crt",
                        "--tls-server-name", "cp3er-env.default.svc.cluster.local"]
            periodSeconds: 10
            timeoutSeconds: 8
          livenessProbe:
            exec:
              command: ["cp3er-env-server", "probe", "--address", "127.0.0.1:50051",
                        "--check", "live", "--tls-ca", "/etc/cp3er/tls.crt",
                        "--tls-server-name", "cp3er-env.default.svc.cluster.local"]
            periodSeconds: 20
            timeoutSeconds: 8
            failureThreshold: 3
          resources:
            # The memory budget defaults to 0.75 x this limit (read from the pod's cgroup).
            requests: { cpu: "2", memory: 4Gi }
            limits: { memory: 4Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: tls, mountPath: /etc/cp3er, readOnly: true }
            - { name: cache, mountPath: /cache }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - name: tls
          secret: { secretName: cp3er-env-tls, defaultMode: 0440 }
        - name: cache
          emptyDir: { sizeLimit: 256Mi }
        - name: tmp
          emptyDir: { sizeLimit: 256Mi }
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: cp3er-env
spec:
  maxUnavailable: 25%
  selector:
    matchLabels: { app: cp3er-env }
