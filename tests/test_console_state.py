"""The console's pure bookkeeping: queue order, requests' ends, labels given exactly once."""

from __future__ import annotations

from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    EpisodeSummary,
    FeedbackLabel,
    FeedbackQuery,
)
from services.teacher_console.state import ConsoleState, Distractor, sparkline


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def request(
    robot: str, confidence: float = 0.5, n: int = 1, wait_s: float = 10.0
) -> AttentionRequest:
    return AttentionRequest(
        robot=robot, n_states=n, confidence=confidence, total_steps=1, wait_s=wait_s
    )


def query(robot: str, request_id: str | None = None, state: int = 3) -> FeedbackQuery:
    return FeedbackQuery(
        robot=robot, episode=0, step=0, total_steps=1, state=state, action=1, request_id=request_id
    )


def test_queue_orders() -> None:
    clock = Clock()
    s = ConsoleState("tutor", clock=clock)
    a = request("a", confidence=0.6)
    clock.now += 1
    b = request("b", confidence=0.1)
    s.on_request(a)
    clock.now += 1
    s.on_request(b)
    assert [e.robot for e in s.queue()] == ["a", "b"]
    s.policy = "confidence"
    assert [e.robot for e in s.queue()] == ["b", "a"]
    # b waited long before (an expired request): it goes first under "waiting"
    s.glance("b").waited_s = 30.0
    s.policy = "waiting"
    assert [e.robot for e in s.queue()] == ["b", "a"]
    assert s.cycle_policy() == "arrival"


def test_request_served_to_the_end() -> None:
    s = ConsoleState("tutor")
    r = request("a", n=2)
    s.on_request(r)
    (grant,) = s.take_next()
    assert isinstance(grant, AttentionGrant) and grant.request_id == r.request_id
    assert s.take_next() == []  # one at a time
    assert s.current_query() is None
    q1 = query("a", r.request_id)
    assert s.on_query(q1)
    label = s.label(1, q1.query_id)
    assert isinstance(label, FeedbackLabel) and label.query_id == q1.query_id
    assert label.label == 1 and label.teacher == "tutor"
    assert s.label(1, q1.query_id) is None  # pressed twice: one label
    q2 = query("a", r.request_id, state=4)
    s.on_query(q2)
    assert s.active is not None and s.active.queries_seen == 2
    s.label(-1, q2.query_id)
    s.on_release(AttentionRelease(request_id=r.request_id, robot="a", by="a", reason="done"))
    assert s.active is None and s.requests[r.request_id].status == "done"
    assert s.labels_given == 2 and s.robots["a"].labels_given == 2


def test_expiry_by_release_and_by_clock() -> None:
    clock = Clock()
    s = ConsoleState("tutor", clock=clock, grace_s=1.0)
    r1, r2 = request("a", wait_s=5), request("b", wait_s=5)
    s.on_request(r1)
    s.on_request(r2)
    s.on_release(AttentionRelease(request_id=r1.request_id, robot="a", by="a", reason="expired"))
    assert [e.robot for e in s.expired()] == ["a"]
    clock.now += 5.5
    assert not s.expire_overdue()
    clock.now += 1.0
    assert s.expire_overdue()
    assert {e.robot for e in s.expired()} == {"a", "b"}
    assert s.queue() == []


def test_away_serves_nobody_and_gives_no_label() -> None:
    s = ConsoleState("tutor", auto_next=True)
    r = request("a")
    out = s.on_request(r)
    assert isinstance(out[0], AttentionGrant)  # auto_next
    (release,) = s.set_present(False)
    assert isinstance(release, AttentionRelease) and release.reason == "away"
    assert release.by == "tutor"
    s.on_request(request("b"))
    assert s.take_next() == []
    q = query("c")
    s.on_query(q)
    assert s.label(1, q.query_id) is None
    assert not s.status().present and s.status().queue_length == 1


def test_skip_paths() -> None:
    s = ConsoleState("tutor")
    r = request("a")
    s.on_request(r)
    (release,) = s.skip(None)  # nothing served: the head of the queue
    assert isinstance(release, AttentionRelease) and release.reason == "skipped"
    q = query("b")
    s.on_query(q)
    (label,) = s.skip(q.query_id)  # an unrequested query: a label with no value
    assert isinstance(label, FeedbackLabel) and label.label is None
    assert s.labels_given == 0
    assert s.skip(None) == []


def test_watch_and_stray_queries() -> None:
    s = ConsoleState("tutor")
    s.on_query(query("a"))
    qb = query("b")
    s.on_query(qb)
    assert s.watch_next() == "a"
    assert s.watch_next() == "b"
    assert s.current_query() == qb
    assert s.watch_next() is None
    # a query of a request not granted here is not shown
    assert not s.on_query(query("a", request_id="elsewhere"))
    assert s.stray_queries == 1
    # a request taken by another teacher leaves the queue
    r = request("c")
    s.on_request(r)
    s.on_grant(AttentionGrant(request_id=r.request_id, robot="c", teacher="mentor"))
    assert s.queue() == []


def test_robots_at_a_glance() -> None:
    s = ConsoleState("tutor")
    for episode, ret in enumerate([-5.0, -1.0, 3.0]):
        s.on_episode(
            EpisodeSummary(
                robot="a",
                condition="amps",
                episode=episode,
                episodes_total=10,
                return_=ret,
                steps=3,
                total_steps=3 * (episode + 1),
                hazards=0,
                terminated=True,
                queries=0,
                labels_positive=0,
                labels_negative=0,
                wall_time_s=0.1,
            )
        )
    g = s.robots["a"]
    assert g.episode == 2 and list(g.returns) == [-5.0, -1.0, 3.0]
    assert sparkline(g.returns) == "▁▅█"
    assert sparkline([]) == "" and sparkline([1.0, 1.0]) == "▅▅"


def test_a_robots_condition_is_known_before_its_first_episode_ends() -> None:
    s = ConsoleState("tutor")
    s.on_request(
        AttentionRequest(
            robot="a",
            n_states=1,
            confidence=0.5,
            total_steps=1,
            wait_s=5.0,
            condition="active_amps",
        )
    )
    assert s.robots["a"].condition == "active_amps" and s.robots["a"].episode is None
    s.on_query(
        FeedbackQuery(
            robot="b", episode=0, step=0, total_steps=1, state=3, action=1, condition="amps"
        )
    )
    assert s.robots["b"].condition == "amps"
    s.on_query(query("b"))  # a message that does not name it leaves it known
    assert s.robots["b"].condition == "amps"


def test_distractor_records_time_on_task() -> None:
    clock = Clock()
    d = Distractor("tutor", seed=1, clock=clock, wall=clock)
    problem = d.current
    clock.now += 10.0
    record = d.answer(problem.expected, teaching_s=4.0)
    assert record.correct and record.problem == problem.text
    assert record.teaching_s == 4.0 and record.time_on_task_s == 6.0
    wrong = d.answer(d.current.expected + 1, teaching_s=4.0)
    assert not wrong.correct
    assert d.stats.answered == 2 and d.stats.correct == 1
    again = Distractor("mentor", seed=1, clock=clock, wall=clock)
    assert again.current.text == problem.text  # same seed, same problems
