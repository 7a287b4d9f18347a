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
    # The memory budget defaults to 0.75 x the container's memory limit (read from its cgroup).
    command: ["--listen", "0.0.0.0", "--port", "50051", "--insecure", "--max-sessions", "8",
              "--max-envs", "16"]
    deploy:
      replicas: 4
      resources:
        limits: { cpus: "2", memory: 4g }
        reservations: { memory: 1g }
    # Docker's default 10 s grace before SIGKILL covers --drain-seconds (10).
    stop_grace_period: 15s
    read_only: true
    tmpfs: ["/tmp", "/home/cp3er/.cache"]
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]
    healthcheck:
      test: ["CMD", "cp3er-env-server", "probe", "--address", "127.0.0.1:50051", "--check", "live"]
      interval: 10s
      timeout: 8s
      start_period: 60s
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
    stop_grace_period: 15s
    # For a GPU host: uncomment.
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }]
