"""Every shipped task describes itself, models itself, draws itself and steps as it did: digests
of its description (features, names, start states), its model, its text pictures and a seeded
random walk, against tests/data/task-descriptions.json.

Rewrite the golden file only when a change is meant to change a task:
``.venv/bin/python -m tests.test_task_descriptions [FILE]``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parent / "data" / "task-descriptions.json"
DOCS = Path(__file__).resolve().parents[1] / "docs" / "own-task.md"
STONES_ID = "mine/SteppingStones-v0"
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "cliff": ("CliffWalking-v1", {}),
    "cliff-slippery": ("CliffWalking-v1", {"is_slippery": True}),
    "frozenlake": ("FrozenLake-v1", {}),
    "frozenlake-still": ("FrozenLake-v1", {"is_slippery": False}),
    "frozenlake8x8": ("FrozenLake-v1", {"map_name": "8x8"}),
    "taxi": ("Taxi-v3", {}),
    "taxi-rainy": ("Taxi-v3", {"is_rainy": True}),
    "grid": ("amps/CautiousGrid-v0", {}),
    "grid-slip": ("amps/CautiousGrid-v0", {"slip": 0.2}),
    "blocks": ("amps/BlocksSymbolic-v0", {}),
    "stones": (STONES_ID, {}),
}
WALK_STEPS = 300


def register_stones() -> None:
    """docs/own-task.md's stepping stones (a task the sim knows nothing of)."""
    page = DOCS.read_text("utf-8")
    code = page.split("## Your own environment", 1)[1].split("```python\n", 1)[1].split("```")[0]
    if STONES_ID not in gym.registry:
        exec(compile(code, str(DOCS), "exec"), {"__name__": "stones"})


def _digest(value: Any) -> str:
    text = json.dumps(value, sort_keys=True, default=lambda v: np.asarray(v).tolist())
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def describe(env_id: str, kwargs: dict[str, Any]) -> dict[str, str]:
    from services.sim.envs import make_task
    from services.sim.messages import description_of, model_of

    register_stones()
    with make_task(env_id, seed=5, **kwargs) as task:
        envelope = {"sent_at", "protocol"}
        description = description_of(task, "r0", env_id).model_dump(mode="json", exclude=envelope)
        model = model_of(task, "r0").model_dump(mode="json", exclude=envelope)
        rng = np.random.default_rng(0)
        first = task.reset()
        texts = [task.render_text(), task.render_text(task.n_states - 1)]
        walk: list[Any] = [first]
        for _ in range(WALK_STEPS):
            outcome = task.step(int(rng.integers(task.n_actions)))
            walk.append(tuple(outcome))
            if outcome.terminated or outcome.truncated:
                walk.append(task.reset())
        texts.append(task.render_text())
        return {
            "description": _digest(description),
            "model": _digest(model),
            "text": _digest(texts),
            "walk": _digest(walk),
            "kind": task.kind,
        }


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_a_task_is_what_it_was(name: str) -> None:
    golden = json.loads(GOLDEN.read_text("utf-8"))[name]
    assert describe(*VARIANTS[name]) == golden


def main(argv: list[str]) -> None:
    out = Path(argv[0]) if argv else GOLDEN
    found = {name: describe(*VARIANTS[name]) for name in sorted(VARIANTS)}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(found, indent=2, sort_keys=True) + "\n", "utf-8")


if __name__ == "__main__":
    main(sys.argv[1:])
