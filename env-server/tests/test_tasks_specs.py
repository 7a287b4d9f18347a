"""Task specs from the cheap path equal those of the envs the sessions make."""

from __future__ import annotations

import pytest

from cp3er_env_server.tasks import MetaWorldEnv, metaworld_bare_spec


@pytest.mark.parametrize("name", ["hammer-v3", "assembly-v3", "reach-v3", "stick-pull-v3"])
def test_metaworld_spec_of_a_bare_env_is_the_sessions_spec(name: str) -> None:
    env = MetaWorldEnv(name)  # the MT1 task set, as a session's env has it
    try:
        full = env.spec
    finally:
        env.close()
    assert metaworld_bare_spec(name) == full
