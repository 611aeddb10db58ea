"""The sim service over in-process Zenoh: every op, and every bad request answered clearly."""

from __future__ import annotations

import pytest

from schemas.messages import (
    EnvDescribeRequest,
    EnvDescription,
    EnvModel,
    EnvModelRequest,
    EnvRender,
    EnvRenderRequest,
    EnvResetReply,
    EnvResetRequest,
    EnvStepReply,
    EnvStepRequest,
)
from services.bus import Bus, RemoteError
from tests.conftest import BusFactory
from tests.helpers import wait_sim

pytestmark = pytest.mark.zenoh


@pytest.fixture
def sim_and_client(make_bus: BusFactory, sim_service: tuple[Bus, object]) -> tuple[Bus, Bus]:
    sim, _ = sim_service
    client = make_bus("learner", "r0")
    wait_sim(client)
    return sim, client


def test_describe_reset_step_render_model(sim_and_client: tuple[Bus, Bus]) -> None:
    _, c = sim_and_client
    k = c.keys
    desc = c.request(
        k.sim("r0", "describe"),
        EnvDescribeRequest(robot="r0", env_id="amps/CautiousGrid-v0", seed=1),
        EnvDescription,
    )
    assert desc.n_actions == 4 and desc.states_listable and desc.features is not None
    assert len(desc.features) == desc.n_states
    state = c.request(k.sim("r0", "reset"), EnvResetRequest(robot="r0"), EnvResetReply).state
    assert state in desc.start_states
    out = c.request(k.sim("r0", "step"), EnvStepRequest(robot="r0", action=1), EnvStepReply)
    assert out.reward == -1.0 and not out.terminated
    render = c.request(k.sim("r0", "render"), EnvRenderRequest(robot="r0"), EnvRender)
    assert render.text
    model = c.request(k.sim("r0", "model"), EnvModelRequest(robot="r0"), EnvModel)
    assert model.n_states == desc.n_states and any(model.hazard)


def test_bad_requests_get_clear_errors(sim_and_client: tuple[Bus, Bus]) -> None:
    _, c = sim_and_client
    k = c.keys
    with pytest.raises(RemoteError, match="send describe first") as info:
        c.request(k.sim("ghost", "step"), EnvStepRequest(robot="ghost", action=0), EnvStepReply)
    assert info.value.code == "unknown_robot"
    with pytest.raises(RemoteError, match="bad_request"):
        c.request(
            k.sim("r1", "describe"),
            EnvDescribeRequest(robot="r1", env_id="Nope-v9"),
            EnvDescription,
        )
    c.request(
        k.sim("r0", "describe"),
        EnvDescribeRequest(robot="r0", env_id="CliffWalking-v1"),
        EnvDescription,
    )
    with pytest.raises(RemoteError) as info:
        c.request(k.sim("r0", "step"), EnvStepRequest(robot="r0", action=0), EnvStepReply)
    assert info.value.code == "not_started"
    c.request(k.sim("r0", "reset"), EnvResetRequest(robot="r0"), EnvResetReply)
    with pytest.raises(RemoteError) as info:
        c.request(k.sim("r0", "step"), EnvStepRequest(robot="r0", action=17), EnvStepReply)
    assert info.value.code == "invalid_action"
    with pytest.raises(RemoteError, match="sent on"):
        c.request(k.sim("r0", "step"), EnvStepRequest(robot="r9", action=0), EnvStepReply)
    with pytest.raises(RemoteError, match="already runs"):
        c.request(
            k.sim("r0", "describe"),
            EnvDescribeRequest(robot="r0", env_id="Taxi-v4"),
            EnvDescription,
        )


def test_garbage_on_every_sim_key_leaves_it_serving(sim_and_client: tuple[Bus, Bus]) -> None:
    sim, c = sim_and_client
    k = c.keys
    garbage = [b"", b"\x00\x01", b"{", b"{}", b'{"protocol":"1.0","type":"env.step.request"}']
    for op in ("describe", "reset", "step", "render", "model"):
        for payload in garbage:
            replies = list(c.session.get(k.sim("r0", op), payload=payload, timeout=2.0))
            assert replies and replies[0].ok is not None
            assert b'"error"' in replies[0].ok.payload.to_bytes()
    assert sim.rejected_total == 5 * len(garbage)
    desc = c.request(
        k.sim("r0", "describe"),
        EnvDescribeRequest(robot="r0", env_id="amps/CautiousGrid-v0"),
        EnvDescription,
    )
    assert desc.n_states > 0


def test_the_sims_help_lists_the_environments_amps_envs_lists(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`amps sim --help` and `amps envs` name the same environments, from the same list."""
    from amps.cli import main
    from services.sim.cli import build_parser

    assert main(["envs"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert listed and "amps/BlocksSymbolic-v0" in listed
    text = " ".join(build_parser().format_help().split())
    named = text.split("Environments: ", 1)[1].split(" (", 1)[0].split(", ")
    assert named == listed
