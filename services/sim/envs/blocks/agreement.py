"""Does the symbolic model say what the physics does? Random transitions run in both modes.

A transition matches when the physics' next state is one the symbolic model gives nonzero
probability. States are drawn uniformly from the live states, actions uniformly from those whose
preconditions hold there (a refused action changes nothing in either mode, by construction).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from services.sim.envs.blocks.env import BlocksPhysicsEnv
from services.sim.envs.blocks.symbolic import ACTIONS, preconditions_hold


@dataclass
class AgreementReport:
    """How often the physics' outcome is one the symbolic model allows, and what differed."""

    n: int = 0
    matched: int = 0
    by_kind: Counter[str] = field(default_factory=Counter)
    """Transitions tried, per action kind."""
    matched_by_kind: Counter[str] = field(default_factory=Counter)
    """Transitions that matched, per action kind."""
    differences: Counter[str] = field(default_factory=Counter)
    """'action: symbolic expected -> physics gave', counted."""
    edge_pushes: int = 0
    """Pushes into the pad (the ones that may fall)."""
    edge_falls: int = 0
    """Of those, how many knocked the block off in physics."""

    @property
    def share(self) -> float:
        return self.matched / self.n if self.n else 1.0

    def lines(self) -> list[str]:
        out = [f"agreement: {self.matched}/{self.n} = {100 * self.share:.1f}% of transitions match"]
        for kind in sorted(self.by_kind):
            out.append(f"  {kind:15s} {self.matched_by_kind[kind]:5d}/{self.by_kind[kind]:<5d}")
        if self.edge_pushes:
            out.append(
                f"  pushes into the pad: {self.edge_falls}/{self.edge_pushes} fell in physics "
                f"({100 * self.edge_falls / self.edge_pushes:.1f}%)"
            )
        for what, count in self.differences.most_common(10):
            out.append(f"  differs x{count}: {what}")
        return out


def compare_modes(n: int, seed: int = 0) -> AgreementReport:
    """Run ``n`` random transitions in physics and check each against the symbolic table."""
    rng = np.random.default_rng(seed)
    env = BlocksPhysicsEnv()
    report = AgreementReport()
    try:
        env.reset(seed=seed)
        world = env.world
        live = [s for s in range(world.n_states) if not world.is_terminal(s)]
        for _ in range(n):
            state = int(rng.choice(live))
            config = world.configs[state]
            valid = [a for a in range(world.n_actions) if preconditions_hold(config, ACTIONS[a])]
            action = int(rng.choice(valid))
            env.set_state(state)
            next_state, *_ = env.step(action)
            allowed = {ns: p for p, ns, _, _ in env.P[state][action] if p > 0}
            kind = ACTIONS[action].kind
            report.n += 1
            report.by_kind[kind] += 1
            if len(allowed) > 1:
                report.edge_pushes += 1
                report.edge_falls += bool(world.fallen_block(next_state) is not None)
            if next_state in allowed:
                report.matched += 1
                report.matched_by_kind[kind] += 1
            else:
                expected = world.describe(max(allowed, key=lambda ns: allowed[ns]))
                report.differences[
                    f"{env.action_names[action]} from [{world.describe(state)}]: "
                    f"expected [{expected}], physics gave [{world.describe(next_state)}]"
                ] += 1
        return report
    finally:
        env.close()
