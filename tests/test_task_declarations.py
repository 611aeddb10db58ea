"""A task declares its own aliases and whether it needs MuJoCo (TaskSpec), and the sim's lists
are made from those declarations."""

from __future__ import annotations

from services.sim.envs.registration import BLOCKS_ID
from services.sim.envs.specs import TASKS, TAXI
from services.sim.envs.tasks import ID_ALIASES, NEEDS_MUJOCO


def test_the_aliases_are_the_tasks_declarations_both_ways() -> None:
    assert ID_ALIASES == {
        "CliffWalking-v0": ("CliffWalking-v1",),
        "CliffWalking-v1": ("CliffWalking-v0",),
        "Taxi-v3": ("Taxi-v4",),
        "Taxi-v4": ("Taxi-v3",),
    }
    assert TAXI.aliases == ("Taxi-v4",)


def test_only_the_physics_blocks_task_needs_mujoco() -> None:
    assert {BLOCKS_ID} == NEEDS_MUJOCO
    for spec in TASKS:
        assert set(spec.needs_mujoco) <= set(spec.ids), spec.kind
