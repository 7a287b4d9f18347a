"""Registered ids, and the generated gRPC code."""

from __future__ import annotations

import importlib.util
import sys

import gymnasium as gym
import pytest
from pyclient_server import REPO, address  # noqa: F401 (pytest fixtures)

from cp3er_client import EnvClient, _proto, env_id, register_server_tasks


@pytest.mark.parametrize(
    ("task", "expected"),
    [
        ("dmc/cheetah_run", "cp3er/dmc-cheetah_run-v0"),
        ("dmc/humanoid_CMU_run", "cp3er/dmc-humanoid_CMU_run-v0"),
        ("metaworld/hammer-v3", "cp3er/metaworld-hammer-v3"),
        ("gym/Hopper-v5", "cp3er/gym-Hopper-v5"),
        ("gym/ALE/Pong-v5", "cp3er/gym-ALE.Pong-v5"),
    ],
)
def test_env_id(task: str, expected: str) -> None:
    assert env_id(task) == expected
    ns, name, version = gym.envs.registration.parse_env_id(expected)
    assert ns == "cp3er" and name and version is not None


def test_env_id_rejects_bare_names() -> None:
    with pytest.raises(ValueError, match="suite"):
        env_id("cheetah_run")


def test_defaults_registered_on_import() -> None:
    for id_ in ("cp3er/dmc-cheetah_run-v0", "cp3er/metaworld-hammer-v3", "cp3er/gym-Hopper-v5"):
        spec = gym.spec(id_)
        assert spec.entry_point == "cp3er_client.env:RemoteEnv"
        assert spec.vector_entry_point == "cp3er_client.vector:RemoteVectorEnv"


def test_every_server_task_has_an_id(address: str) -> None:
    with EnvClient(address) as client:
        names = [t.name for t in client.list_tasks()]
    assert "dmc/cheetah_run" in names and "metaworld/hammer-v3" in names
    ids = register_server_tasks(address)
    assert len(ids) == len(names) == len(set(ids))
    for name, id_ in zip(names, ids, strict=True):
        assert gym.spec(id_).kwargs["task"] == name


def test_the_shared_generator_writes_a_loadable_set(tmp_path) -> None:
    """proto/python/cp3er_protogen.py, the build step of both packages."""
    sys.path.insert(0, str(REPO / "proto" / "python"))
    try:
        import cp3er_protogen as gen
    finally:
        sys.path.pop(0)
    proto_root = REPO / "proto"
    assert gen.is_fresh(_proto.PB_DIR, proto_root)
    assert not gen.is_fresh(tmp_path, proto_root)
    gen.generate(proto_root, tmp_path)
    assert gen.is_fresh(tmp_path, proto_root)
    assert "source" not in gen.read_stamp(tmp_path)
    (tmp_path / "env_pb2.pyi").unlink()  # an incomplete set is not fresh
    assert not gen.is_fresh(tmp_path, proto_root)
    gen.generate(proto_root, tmp_path, record_source=True)
    assert gen.read_stamp(tmp_path)["source"] == str(proto_root.resolve() / gen.PROTO_FILE)
    grpc_module = (tmp_path / "env_pb2_grpc.py").read_text()
    assert "from . import env_pb2" in grpc_module and "from cp3er" not in grpc_module
    # The generated messages module loads on its own.
    spec = importlib.util.spec_from_file_location("_cp3er_test_env_pb2", tmp_path / "env_pb2.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.pop("_cp3er_test_env_pb2", None)
    spec.loader.exec_module(module)
    assert module.StepRequest(session_id="x").session_id == "x"
