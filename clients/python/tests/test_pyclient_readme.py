"""The grpcurl lines in clients/README.md name real methods and well-formed requests."""

from __future__ import annotations

import json
import re
from pathlib import Path

from google.protobuf import json_format
from pyclient_server import address  # noqa: F401 (pytest fixtures)

from cp3er_client.client import pb

README = Path(__file__).resolve().parents[2] / "README.md"


def test_grpcurl_requests_parse() -> None:
    text = README.read_text()
    block = text.split("```sh\ngrpcurl", 1)[1].split("```", 1)[0]
    calls = re.findall(
        r"-d (['\"])(.*?)\1\s*\\?\s*\S+ cp3er\.env\.v1\.EnvService/(\w+)", block, re.S
    )
    methods = [method for _, _, method in calls]
    assert methods == ["ListTasks", "OpenSession", "Reset", "Step", "CloseSession"]
    service = pb.DESCRIPTOR.services_by_name["EnvService"]
    for quote, payload, method in calls:
        if quote == '"':
            payload = payload.replace('\\"', '"').replace("$SID", "s-1")
        request_type = service.methods_by_name[method].input_type
        message = getattr(pb, request_type.name)()
        json_format.Parse(payload, message)  # raises on an unknown field or a bad value
        assert json.loads(payload)  # and it is plain JSON
    step = pb.StepRequest()
    json_format.Parse(calls[3][1].replace('\\"', '"').replace("$SID", "s-1"), step)
    assert len(step.actions) == 6  # cheetah_run's action_dim


def test_reflection_lists_the_service(address: str) -> None:
    """What `grpcurl list` relies on: the server answers reflection for our service."""
    import grpc
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
        ProtoReflectionDescriptorDatabase,
    )

    with grpc.insecure_channel(address) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        assert "cp3er.env.v1.EnvService" in database.get_services()
        service = database.FindFileContainingSymbol("cp3er.env.v1.EnvService")
        assert service.name == "cp3er/env/v1/env.proto"
