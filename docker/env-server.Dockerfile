# The env server: DeepMind Control, Meta-World v3 and Gymnasium behind gRPC, rendering headless
# through Mesa (EGL, or OSMesa). Build from the repository root (.dockerignore keeps the build
# context small):
#   docker build -f docker/env-server.Dockerfile -t cp3er-env-server .
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends \
      libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 libglfw3 \
    && rm -rf /var/lib/apt/lists/*
# An unprivileged user (uid 10001) runs the server; its home holds the spec/cost cache.
RUN groupadd --system --gid 10001 cp3er \
    && useradd --system --uid 10001 --gid 10001 --create-home --home-dir /home/cp3er cp3er
WORKDIR /opt/cp3er
COPY env-server/requirements.txt env-server/requirements.txt
# The server needs no torch: install every pin but torch, the test tools and matplotlib (docs). (packaging stays:
# Gymnasium's MuJoCo rendering imports it at run time.)
RUN grep -v -E '^(torch|pytest|pytest-timeout|hypothesis|ruff|matplotlib)==' env-server/requirements.txt \
      > /tmp/server-requirements.txt \
    && pip install --no-cache-dir -r /tmp/server-requirements.txt \
    && python -c "import packaging, grpc_health"
COPY proto proto
COPY env-server env-server
RUN pip install --no-cache-dir --no-deps -e env-server
# MALLOC_ARENA_MAX: fewer malloc arenas, so memory freed by closed sessions is reused rather
# than held per thread (the memory budget counts resident memory).
ENV MUJOCO_GL=egl MALLOC_ARENA_MAX=2 PYTHONUNBUFFERED=1 XDG_CACHE_HOME=/home/cp3er/.cache
USER 10001:10001
EXPOSE 50051
# Liveness: the process answers the gRPC health service (exempt from the token). A server
# started with TLS needs `--tls-ca` and `--tls-server-name` here (see docker/k8s/env-farm.yaml).
HEALTHCHECK --interval=15s --timeout=8s --start-period=60s --retries=3 \
  CMD ["cp3er-env-server", "probe", "--address", "127.0.0.1:50051", "--check", "live"]
# Listening beyond loopback needs TLS and a token, or --insecure on a private network.
ENTRYPOINT ["cp3er-env-server"]
CMD ["--listen", "0.0.0.0", "--port", "50051", "--insecure"]
