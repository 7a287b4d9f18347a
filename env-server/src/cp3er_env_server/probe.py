"""`cp3er-env-server probe`: a gRPC health check client for exec probes.

Docker's HEALTHCHECK and Kubernetes' exec probes run it inside the container. Unlike Kubernetes'
built-in gRPC probe it speaks TLS (verifying the server's certificate against --tls-ca) and
sends the token, so it works whatever the server was started with. Exit status: 0 when the
service is SERVING, 1 otherwise (NOT_SERVING, unreachable, timed out), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

SERVICES = {"ready": "cp3er.env.v1.EnvService", "live": ""}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cp3er-env-server probe",
        description="Checks an env server's health service; exit 0 when SERVING.",
    )
    p.add_argument("--address", default="127.0.0.1:50051",
                   help="host:port of the server (default 127.0.0.1:50051)")
    p.add_argument("--check", choices=tuple(SERVICES), default="ready",
                   help="ready: the server can take a new session (NOT_SERVING when it cannot "
                   "render or is at its budget); live: the process serves calls")
    p.add_argument("--tls-ca", type=Path,
                   help="PEM certificates to verify the server with (its own certificate for a "
                   "self-signed one); connects with TLS when given")
    p.add_argument("--tls-server-name",
                   help="the name to verify the certificate for, when it differs from the "
                   "address's host (e.g. the Service name while probing 127.0.0.1)")
    p.add_argument("--token-file", type=Path,
                   help="token to send (or CP3ER_ENV_TOKEN); health needs none, but a proxy "
                   "in front of the server may")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds (default 5)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    token = os.environ.get("CP3ER_ENV_TOKEN", "")
    if args.token_file:
        try:
            token = args.token_file.read_text().strip()
        except OSError as e:
            print(f"probe: --token-file: {e}", file=sys.stderr)
            return 2
    if args.tls_ca:
        try:
            ca = args.tls_ca.read_bytes()
        except OSError as e:
            print(f"probe: --tls-ca: {e}", file=sys.stderr)
            return 2
        opts = []
        if args.tls_server_name:
            opts.append(("grpc.ssl_target_name_override", args.tls_server_name))
        channel = grpc.secure_channel(
            args.address, grpc.ssl_channel_credentials(root_certificates=ca), options=opts
        )
    else:
        channel = grpc.insecure_channel(args.address)
    service = SERVICES[args.check]
    metadata = [("authorization", f"Bearer {token}")] if token else None
    try:
        with channel:
            resp = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service),
                timeout=args.timeout,
                metadata=metadata,
            )
    except grpc.RpcError as e:
        print(f"probe: {args.address}: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
    print(f"{args.address} {args.check} ({service or 'server'}): {status}")
    return 0 if resp.status == health_pb2.HealthCheckResponse.SERVING else 1


if __name__ == "__main__":
    sys.exit(main())
