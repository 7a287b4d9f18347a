# The cp3er agent. The binary finds libtorch through an rpath to the venv's torch, so the
# runtime image keeps the venv at the path it was built at. Build from the repository root:
#   docker build -f docker/agent.Dockerfile -t cp3er-agent .
FROM rust:1-bookworm AS build
WORKDIR /opt/cp3er
RUN apt-get update && apt-get install -y --no-install-recommends python3-venv && rm -rf /var/lib/apt/lists/*
COPY env-server/requirements.txt env-server/requirements.txt
RUN python3 -m venv .venv && .venv/bin/pip install --no-cache-dir "$(grep -E '^torch==' env-server/requirements.txt)"
COPY Cargo.toml Cargo.lock ./
COPY proto proto
COPY agent agent
RUN LIBTORCH_USE_PYTORCH=1 PATH=/opt/cp3er/.venv/bin:$PATH cargo build --release -p cp3er

FROM python:3.11-slim-bookworm
RUN apt-get update && apt-get install -y --no-install-recommends fonts-dejavu-core && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/cp3er
COPY --from=build /opt/cp3er/.venv /opt/cp3er/.venv
COPY --from=build /opt/cp3er/target/release/cp3er /usr/local/bin/cp3er
VOLUME /runs
ENTRYPOINT ["cp3er"]
CMD ["info"]
