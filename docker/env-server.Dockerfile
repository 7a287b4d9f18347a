# The env server: DeepMind Control, Meta-World v3 and Gymnasium behind gRPC, rendering headless
# through Mesa (EGL, or OSMesa). Build from the repository root:
#   docker build -f docker/env-server.Dockerfile -t cp3er-env-server .
FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends \
      libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 libglfw3 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/cp3er
COPY env-server/requirements.txt env-server/requirements.txt
# The server needs no torch: install every pin but torch and the test tools.
RUN grep -v -E '^(torch|pytest|hypothesis|ruff)==' env-server/requirements.txt > /tmp/server-requirements.txt \
    && pip install --no-cache-dir -r /tmp/server-requirements.txt
COPY proto proto
COPY env-server env-server
RUN pip install --no-cache-dir --no-deps -e env-server
ENV CP3ER_PROTO_DIR=/opt/cp3er/proto MUJOCO_GL=egl
EXPOSE 50051
# Listening beyond loopback needs TLS and a token, or --insecure on a private network.
ENTRYPOINT ["cp3er-env-server"]
CMD ["--listen", "0.0.0.0", "--port", "50051", "--insecure"]
