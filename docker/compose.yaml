# N env servers and one agent that trains on all of them:
#   docker compose -f docker/compose.yaml up --scale env-server=4
# The agent resolves the service name `env-server` to every replica's address (one session each).
services:
  env-server:
    build:
      context: ..
      dockerfile: docker/env-server.Dockerfile
    image: cp3er-env-server
    # A private compose network: no TLS. Across machines use --tls-cert/--tls-key/--token-file.
    command: ["--listen", "0.0.0.0", "--port", "50051", "--insecure", "--max-sessions", "8"]
    deploy:
      replicas: 4
    healthcheck:
      test: ["CMD", "python", "-c", "import grpc,sys; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; sys.exit(0 if g.HealthStub(grpc.insecure_channel('127.0.0.1:50051')).Check(h.HealthCheckRequest(), timeout=5).status == 1 else 1)"]
      interval: 10s
      retries: 12
  agent:
    build:
      context: ..
      dockerfile: docker/agent.Dockerfile
    image: cp3er-agent
    depends_on:
      env-server:
        condition: service_healthy
    command: ["train", "--task", "dmc/cheetah_run", "--servers", "env-server:50051", "--envs-per-server", "2", "--out", "/runs/cheetah"]
    volumes:
      - ./runs:/runs
    # For a GPU host: uncomment.
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }]
