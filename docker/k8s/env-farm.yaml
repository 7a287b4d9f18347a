# A remote env farm: a Deployment of env servers and a headless Service. The agent resolves the
# service name to every pod's address and opens one session on each:
#   cp3er train --task dmc/cheetah_run --servers cp3er-env.default.svc.cluster.local:50051
# The servers use TLS and a shared token from the Secret `cp3er-env-tls`
# (kubectl create secret generic cp3er-env-tls --from-file=tls.crt --from-file=tls.key --from-file=token).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cp3er-env
spec:
  replicas: 8
  selector:
    matchLabels: { app: cp3er-env }
  template:
    metadata:
      labels: { app: cp3er-env }
    spec:
      containers:
        - name: env-server
          image: cp3er-env-server
          args: ["--listen", "0.0.0.0", "--port", "50051", "--tls-cert", "/etc/cp3er/tls.crt",
                 "--tls-key", "/etc/cp3er/tls.key", "--token-file", "/etc/cp3er/token",
                 "--max-sessions", "4", "--idle-timeout", "600"]
          ports:
            - { containerPort: 50051, name: grpc }
          # Kubernetes' grpc probe speaks plaintext, and these servers use TLS: probe the port.
          readinessProbe:
            tcpSocket: { port: 50051 }
          livenessProbe:
            tcpSocket: { port: 50051 }
            initialDelaySeconds: 30
          resources:
            requests: { cpu: "2", memory: 2Gi }
          volumeMounts:
            - { name: tls, mountPath: /etc/cp3er, readOnly: true }
      volumes:
        - name: tls
          secret: { secretName: cp3er-env-tls }
---
apiVersion: v1
kind: Service
metadata:
  name: cp3er-env
spec:
  clusterIP: None
  selector: { app: cp3er-env }
  ports:
    - { name: grpc, port: 50051, targetPort: 50051 }
