"""One feedback model per teacher (`[trainer] scope = "teacher"`): the labels a teacher gives
all its robots on one task, pooled, and each robot's view of them, by a rule that does not
depend on timing.

A robot's clock, for its model, is its value snapshots: a label belongs to the *interval* of
its robot's snapshots it arrived in (0 before the first snapshot, k after the k-th). The rule:

    robot r's predictions after its k-th snapshot, with n labels of its own, are made from its
    own first n labels and, of every other robot of the pool, the labels that robot received
    before its own k-th snapshot (a robot that is done counts as past every snapshot).

So the others' labels enter a robot's model only at its snapshots, a whole interval at a time,
in a fixed order (the robots by id, each robot's labels in the order it received them), and its
own labels as they come. In repeatable mode a robot waits for its predictions, so after its k-th
snapshot it waits until every other robot of the pool has sent its k-th snapshot or is done:
the robots wait for each other every `values_every` actions, and the pool's label order, where
the model's fits fall and every prediction are the same on a quiet machine or a loaded one, in
one process or over the bus. No robot waits for one that waits for it: a robot waits only for
others to reach a snapshot it has reached itself.

Without synchronisation (a person teaching, in wall-clock time) a robot's view takes every label
of the pool as soon as it refreshes: a robot joining late starts from all its teacher has
taught. So does a *guest* of a synchronised pool, a robot that is not one of its members (not
in the study's roster: one started by hand into a running study): it waits for nobody and takes
every label, and the members take none of its labels and do not wait for it, so what they do
still does not depend on timing. `TeacherPool` holds the labels and the robots' clocks; no
Zenoh here.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from services.trainer.model import Label


@dataclass
class TeacherPool:
    """The labels one teacher gave the robots of one task, with each robot's clock and each
    robot's view of them (how many of every robot's labels its model has taken)."""

    members: tuple[str, ...] = ()
    """The robots known to share the pool from the start (the study's roster); others join as
    they come (guests, when the pool is synchronised)."""
    synchronised: bool = False
    """Whether a robot's view takes the others' labels by the rule above (and waits for them)."""
    given: dict[str, list[tuple[int, Label]]] = field(default_factory=dict)
    """Each robot's labels in the order they arrived, with the interval each arrived in."""
    snapshots: dict[str, int] = field(default_factory=dict)
    """Each robot's snapshots so far."""
    done: set[str] = field(default_factory=set)
    """Robots that have finished: all their labels are in."""
    fed: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per robot, how many of each robot's labels (its own included) its model has taken."""
    team: dict[str, dict[tuple[int, int], list[int]]] = field(default_factory=dict)
    """Per robot, the other robots' labels its view has taken: per (state, action), the
    positive and the negative ones."""

    def __post_init__(self) -> None:
        self.members = tuple(sorted(set(self.members)))

    @property
    def robots(self) -> list[str]:
        """Every robot of the pool, by id."""
        return sorted(set(self.members) | set(self.given) | set(self.fed))

    def join(self, robot: str) -> None:
        """A robot's model starts (again) from nothing: its view has taken no label."""
        self.given.setdefault(robot, [])
        self.fed[robot] = {}
        self.team[robot] = {}

    def add(self, robot: str, label: Label, at: int | None = None) -> None:
        """A label `robot` received, in its current interval; or, with `at`, at that time of
        another clock, whose views are then taken at that clock's times (`take`): the fleet's
        action clock of a teacher with limited time, where robots wait for the teacher
        (amps/inprocess.py's `LocalTeam` says when a view is ready; over the bus, the trainer
        service's `_fleet_ready`, from the teacher's `FleetProgress`)."""
        interval = self.snapshots.get(robot, 0) if at is None else at
        self.given.setdefault(robot, []).append((interval, label))

    def at_snapshot(self, robot: str, seq: int) -> None:
        """`robot` sent its snapshot `seq` (its seq-th)."""
        self.snapshots[robot] = max(self.snapshots.get(robot, 0), seq)

    def finish(self, robot: str) -> None:
        """`robot` is done: the labels it has are all it will have."""
        self.done.add(robot)

    def own(self, robot: str) -> int:
        """Labels of its own that `robot`'s view has taken."""
        return self.fed.get(robot, {}).get(robot, 0)

    def synchronised_view(self, robot: str) -> bool:
        """Whether `robot`'s view follows the rule (a member of a synchronised pool)."""
        return self.synchronised and robot in self.members

    def ready(self, robot: str, snapshot: int) -> bool:
        """Whether `robot`'s view after its snapshot `snapshot` can be made: every other member
        has reached that snapshot or is done (always, for a view that is not synchronised)."""
        if not self.synchronised_view(robot):
            return True
        return all(
            self.snapshots.get(other, 0) >= snapshot or other in self.done
            for other in self.members
            if other != robot
        )

    def take(self, robot: str, snapshot: int) -> list[Label]:
        """The labels `robot`'s view is to take now, after its snapshot `snapshot` (`ready`):
        the others' due by the rule, by robot id, then its own new ones; marked taken."""
        fed = self.fed.setdefault(robot, {})
        counts = self.team.setdefault(robot, {})
        synchronised = self.synchronised_view(robot)
        labels: list[Label] = []
        for other in self.members if synchronised else self.robots:
            if other == robot:
                continue
            given = self.given.get(other, [])
            start = end = fed.get(other, 0)
            if synchronised:
                while end < len(given) and given[end][0] < snapshot:
                    end += 1
            else:
                end = len(given)
            for _, label in given[start:end]:
                labels.append(label)
                count = counts.setdefault((label.state, label.action), [0, 0])
                count[0 if label.sign > 0 else 1] += 1
            fed[other] = end
        mine = self.given.get(robot, [])
        labels.extend(label for _, label in mine[fed.get(robot, 0) :])
        fed[robot] = len(mine)
        return labels

    def team_counts(self, robot: str) -> list[tuple[int, int, int, int]]:
        """The labels of the other robots that `robot`'s view has taken, per (state, action):
        (state, action, positive, negative), by state and action."""
        counts = self.team.get(robot, {})
        return [(s, a, pos, neg) for (s, a), (pos, neg) in sorted(counts.items())]


def teams_of(rosters: Iterable[Iterable[str]]) -> dict[str, int]:
    """Robot id → the index of its team in `rosters` (a robot named twice keeps its first)."""
    team: dict[str, int] = {}
    for index, roster in enumerate(rosters):
        for robot in roster:
            team.setdefault(robot, index)
    return team
