"""The decision core: conditions are classes registered by name, run by the in-process engine."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from itertools import pairwise

import numpy as np
import pytest

from amps.inprocess import Engine
from schemas.messages import EpisodeSummary, FeedbackLabel, FeedbackQuery
from schemas.study import StudyFileError, StudySpec, parse_study, uses_model, uses_teacher
from services.learner.conditions import REGISTRY, Condition, condition_class, describe, register
from services.learner.robot import Robot, Transition

PAPER = {
    "q_learning",
    "policy_shaping",
    "amps",
    "active_amps",
    "active_amps_no_requests",
    "random_requests",
}


def study(condition: str, episodes: int = 8, **learner: object) -> StudySpec:
    return parse_study(
        {
            "study": {"id": "cond", "episodes": episodes, "seed": 4},
            "teacher": {"policy": "cautious", "consistency": 0.9},
            "learner": {"values_every": 10, **learner},
            "trainer": {"classifier": "knn"},
            "robots": [{"condition": condition}],
        }
    )


def bare_robot(spec: StudySpec) -> Robot:
    """The study's first robot with no teacher or model behind it (its condition's rule is
    not run: q_learning), to drive its parts by hand."""
    from amps.inprocess import LocalEnv
    from services.learner.robot import Ports
    from services.sim.envs import make_task
    from services.sim.messages import description_of

    [run_spec] = spec.robot_runs()
    task = make_task(run_spec.env.id, seed=0)
    return Robot(
        run_spec.model_copy(update={"condition": "q_learning"}),
        description_of(task, run_spec.robot, run_spec.env.id),
        Ports(LocalEnv(task)),
    )


def run(spec: StudySpec) -> list[EpisodeSummary]:
    episodes: list[EpisodeSummary] = []
    Engine(spec, lambda _key, _msg: None).run_robot(spec.robot_runs()[0], episodes.append)
    return episodes


def test_the_papers_conditions_are_registered_with_their_traits() -> None:
    assert set(REGISTRY) >= PAPER
    assert not uses_teacher("q_learning") and not uses_model("q_learning")
    assert uses_teacher("policy_shaping") and not uses_model("policy_shaping")
    assert uses_teacher("active_amps") and uses_model("active_amps")
    assert condition_class("amps").scheduled and not condition_class("active_amps").scheduled
    assert all(describe(name) for name in REGISTRY)


def test_a_study_names_an_unknown_condition_and_the_known_ones() -> None:
    with pytest.raises(StudyFileError, match=r"unknown condition 'nope'.*active_amps"):
        study("nope")


@pytest.fixture
def greedy_asker() -> Iterator[type[Condition]]:
    @register
    class GreedyAsker(Condition):
        """Takes the greedy shaped action and asks the teacher about every tenth."""

        name = "test_greedy_asker"
        uses_teacher = True

        def step(self, episode: int, state: int, fresh: bool) -> Transition | None:
            robot = self.robot
            ask = robot.clock % 10 == 0
            return robot.take(episode, state, robot.agent.greedy_action(state), query=ask)

    yield GreedyAsker
    del REGISTRY[GreedyAsker.name]


def test_a_new_condition_is_one_registered_class(greedy_asker: type[Condition]) -> None:
    spec = study(greedy_asker.name)
    [robot] = spec.robot_runs()
    assert robot.teacher == "oracle" and robot.trainer is None and robot.repeatable
    episodes = run(spec)
    assert len(episodes) == 8
    steps = sum(e.steps for e in episodes)
    assert sum(e.queries for e in episodes) == len(range(0, steps, 10))
    assert sum(e.labels_positive + e.labels_negative for e in episodes) > 0
    assert {e.condition for e in episodes} == {greedy_asker.name}


@pytest.mark.parametrize("condition", sorted(PAPER))
def test_each_condition_repeats_exactly_in_process(condition: str) -> None:
    spec = study(condition, episodes=4, confidence_threshold=0.7, n_states=2, t_cap=10)
    first, second = run(spec), run(spec)
    strip = {"wall_time_s", "sent_at", "summary_id"}
    assert [e.model_dump(exclude=strip) for e in first] == [
        e.model_dump(exclude=strip) for e in second
    ]
    if uses_teacher(condition):
        assert sum(e.labels_positive + e.labels_negative for e in first) > 0


def test_stand_in_model_labels_count_once_and_give_way_to_the_teacher() -> None:
    spec = study("active_amps", model_labels="stand_in", model_label_weight=0.5)
    robot = bare_robot(spec)
    robot.belief.p[3, 1], robot.belief.kappa[3, 1] = 0.9, 0.95
    for _ in range(5):  # confident on every visit: Δ moves once
        robot.model_label(3, 1)
    assert robot.agent.delta[3, 1] == 0.5 and robot.stats.model_labels == 1
    robot.belief.p[3, 1] = 0.1  # φ changes its mind: the stand-in follows
    robot.model_label(3, 1)
    assert robot.agent.delta[3, 1] == -0.5
    robot.belief.kappa[3, 1] = 0.1  # no longer confident: nothing stands in
    robot.model_label(3, 1)
    assert robot.agent.delta[3, 1] == 0.0
    robot.belief.kappa[3, 1] = 0.95
    robot.model_label(3, 1)
    robot.apply_label(3, 1, 1)  # the teacher's label replaces φ's
    assert robot.agent.delta[3, 1] == 1.0
    robot.model_label(3, 1)
    assert robot.agent.delta[3, 1] == 1.0


def test_model_labels_defer_to_the_teacher_or_accumulate_until_taught() -> None:
    for mode, after in [("defer", -1.0), ("until_taught", -1.0), ("accumulate", 4.0)]:
        spec = study("active_amps", model_labels=mode)
        robot = bare_robot(spec)
        robot.belief.p[3, 1], robot.belief.kappa[3, 1] = 0.9, 0.95  # sure, and wrong
        for _ in range(3):
            robot.model_label(3, 1)
        assert robot.agent.delta[3, 1] == 3.0
        robot.apply_label(3, 1, -1)  # the teacher disapproves
        for _ in range(2):
            robot.model_label(3, 1)
        assert robot.agent.delta[3, 1] == after, mode
        robot.belief.p[4, 1], robot.belief.kappa[4, 1] = 0.9, 0.95  # sure, and right
        robot.model_label(4, 1)
        robot.apply_label(4, 1, 1)  # the teacher agrees
        robot.model_label(4, 1)
        agreed = {"defer": 3.0, "until_taught": 1.0, "accumulate": 3.0}[mode]
        assert robot.agent.delta[4, 1] == agreed, mode


def test_everywhere_model_labels_stand_in_at_every_state_and_give_way_to_the_teacher() -> None:
    spec = study("active_amps", model_labels="everywhere", confidence_threshold=0.9)
    robot = bare_robot(spec)
    b = robot.belief
    b.p[3, 1], b.kappa[3, 1] = 0.9, 0.95  # sure it is good, in a state never visited
    b.p[5, 0], b.kappa[5, 0] = 0.1, 0.99  # sure it is bad
    b.p[6, 2], b.kappa[6, 2] = 0.9, 0.5  # unsure: nothing stands in
    robot.spread_model_labels()
    robot.spread_model_labels()  # the same beliefs again: counted once
    assert (robot.agent.delta[3, 1], robot.agent.delta[5, 0], robot.agent.delta[6, 2]) == (1, -1, 0)
    assert robot.stats.model_labels == 2
    robot.apply_label(3, 1, -1)  # the teacher's label replaces φ's, and φ's stays out
    robot.spread_model_labels()
    assert robot.agent.delta[3, 1] == -1
    b.kappa[5, 0] = 0.2  # no longer sure
    robot.spread_model_labels()
    assert robot.agent.delta[5, 0] == 0 and robot.stats.model_labels == 2


@pytest.mark.parametrize(
    "settings",
    [
        {"request_at": "here"},
        {"t_schedule": "adaptive"},
        {"request_at": "least_confident", "t_schedule": "increasing"},
        {"ask_about": "policy"},
        {"ask_about": "until_approved", "t_agreement": 0.5},
        {"away_rule": "shaping"},
        {"unsure_of": "choice"},
        {"block_questions": "unsure", "t_judged_on": "net"},
        {"audit_cap": 50},
        {"model_labels": "everywhere"},
        {"audit_on_hazard": False},
        {"model_labels": "accumulate"},
        {"model_labels": "until_taught"},
        {"ask_next": "policy"},
        {"ask_after_failure": False},
        {"request_follows": "label"},
        {"labels_settle": True},
        {"ask_elsewhere": "spare"},
    ],
    ids=[
        "here",
        "adaptive",
        "walk-increasing",
        "ask-policy",
        "until-approved",
        "shaping",
        "unsure-of-choice",
        "unsure-questions-net",
        "audit-every-t-cap",
        "everywhere",
        "no-audit-on-hazard",
        "accumulate",
        "until-taught",
        "ask-next-policy",
        "no-ask-after-failure",
        "request-follows-label",
        "labels-settle",
        "ask-elsewhere",
    ],
)
def test_where_and_how_often_active_amps_asks_repeats_exactly(settings: dict[str, str]) -> None:
    first = run(study("active_amps", **settings))
    again = run(study("active_amps", **settings))
    strip = {"wall_time_s", "sent_at", "summary_id"}
    assert [e.model_dump(exclude=strip) for e in first] == [
        e.model_dump(exclude=strip) for e in again
    ]
    assert sum(e.attention_requests for e in first) > 0
    assert sum(e.labels_positive + e.labels_negative for e in first) > 0


def test_until_approved_asks_again_in_the_same_state_after_a_disapproval() -> None:
    # Asking at every step (with unsure_of = choice an alternative the model is sure of is taken
    # unasked, and the next question may come a step later).
    spec = study(
        "active_amps",
        episodes=6,
        ask_about="until_approved",
        n_states=3,
        unsure_of="state",
        ask_elsewhere="never",  # no spare questions elsewhere between a request's own
    )
    sent: list[object] = []
    Engine(spec, lambda _key, msg: sent.append(msg)).run_robot(spec.robot_runs()[0], lambda _: None)
    queries = [m for m in sent if isinstance(m, FeedbackQuery) and m.request_id]
    labels = {m.query_id: m.label for m in sent if isinstance(m, FeedbackLabel)}
    again = 0
    for first, second in pairwise(queries):
        if first.request_id == second.request_id and labels.get(first.query_id) == -1:
            assert (second.state, second.total_steps) == (first.state, first.total_steps)
            assert second.action != first.action
            again += 1
        if first.request_id == second.request_id and labels.get(first.query_id) == 1:
            assert second.total_steps == first.total_steps + 1  # approved: taken, moved on
    assert again > 0
    per_request = Counter(q.request_id for q in queries)
    assert max(per_request.values()) <= 3


@pytest.mark.parametrize("follows", ["net", "label"])
def test_in_a_request_the_robot_acts_on_the_teachers_net_judgement(
    monkeypatch: pytest.MonkeyPatch, follows: str
) -> None:
    robot = bare_robot(
        study("active_amps", n_states=2, request_follows=follows, ask_elsewhere="never")
    )
    active = condition_class("active_amps")(robot)
    answers: list[int] = []
    taken: list[tuple[int, int]] = []

    def ask(state: int, action: int, *_: object) -> FeedbackLabel:
        label = answers.pop(0)
        robot.inbox.on_label(
            FeedbackLabel(
                query_id=f"q{len(taken)}",
                robot=robot.name,
                teacher="t",
                state=state,
                action=action,
                label=label,
            )
        )
        return FeedbackLabel(
            query_id="q", robot=robot.name, teacher="t", state=state, action=action, label=label
        )

    def take(episode: int, state: int, action: int, **_: object) -> Transition:
        taken.append((state, action))
        return Transition(state=state, reward=0.0, terminated=True, truncated=False, hazard=False)

    monkeypatch.setattr(robot, "request_attention", lambda _confidence: "r")
    monkeypatch.setattr(robot, "release", lambda *_: None)
    monkeypatch.setattr(robot, "ask", ask)
    monkeypatch.setattr(robot, "take", take)
    state = robot.ports.env.reset(0)
    for action in range(4):  # the teacher approved 1 five times and disapproved 2 five times
        for _ in range(5):
            robot.apply_label(state, action, 1 if action == 1 else -1)
    answers[:] = [-1, 1]  # a stray disapproval of 1 (then, if asked, an approval of the next)
    active.attention_block(0, state, 0.0, first=1)
    assert len(answers) == (1 if follows == "net" else 0)  # net: 1 taken, no more questions
    answers[:] = [1]  # a stray approval of 2
    active.attention_block(0, state, 0.0, first=2)
    if follows == "net":  # the earlier labels outweigh each stray one
        assert taken == [(state, 1), (state, 1)]
    else:  # the last label decides: another action after the disapproval, 2 after the approval
        assert taken[0][1] != 1 and taken[1] == (state, 2)


def test_asking_only_where_unsure_asks_fewer_questions_on_the_same_seed() -> None:
    def questions(**settings: object) -> int:
        # the rule these were measured with: after a disapproval, the policy's next choice
        # and no spare questions elsewhere
        spec = study(
            "active_amps",
            episodes=12,
            n_states=3,
            ask_next="policy",
            ask_elsewhere="never",
            **settings,
        )
        episodes = run(spec)
        return sum(e.queries for e in episodes)

    every = questions(unsure_of="state")
    assert 0 < questions(unsure_of="state", block_questions="unsure") < every
    assert 0 < questions(unsure_of="choice") < every


def test_the_adaptive_t_judges_the_model_by_a_label_or_by_the_teachers_net_judgement() -> None:
    from services.learner.active import predicted_right

    assert predicted_right(1, 1, 0, "label") and not predicted_right(1, -1, 5, "label")
    assert predicted_right(1, -1, 5, "net")  # one stray label against five: still right
    assert predicted_right(1, -1, 1, "net")  # a tie is no evidence against the model
    assert not predicted_right(1, -1, 0, "net") and not predicted_right(-1, 1, 2, "net")


def test_audits_space_out_while_the_model_proves_right_and_checkpoint() -> None:
    spec = study("active_amps", t_cap=50, audit_cap=300)
    robot = bare_robot(spec)
    active = condition_class("active_amps")(robot)
    spacing = []
    for share_right in [1.0, 1.0, 1.0, 1.0, 0.0, 1.0]:
        active.auditing = True
        active.after_block(share_right)
        spacing.append(active.audit_every)
    assert spacing == [100, 200, 300, 300, 50, 100]
    active.after_block(0.0)  # a request where the model was unsure: the spacing stays
    assert active.audit_every == 100
    again = condition_class("active_amps")(robot)
    again.restore_state(active.checkpoint_state())
    assert again.audit_every == 100


def test_a_hazard_sets_the_audit_spacing_back(monkeypatch: pytest.MonkeyPatch) -> None:
    fall = Transition(state=0, reward=-1.0, terminated=True, truncated=False, hazard=True)
    for on_hazard, expected in [(True, 50), (False, 400)]:
        spec = study("active_amps", t_cap=50, audit_cap=800, audit_on_hazard=on_hazard)
        robot = bare_robot(spec)
        active = condition_class("active_amps")(robot)
        active.audit_every = 400
        monkeypatch.setattr(active, "_decide", lambda *_: fall)
        assert active.step(0, 3, True) is fall
        assert active.audit_every == expected


def test_after_a_disapproval_the_next_question_is_the_models_likeliest_action() -> None:
    robot = bare_robot(study("active_amps", ask_next="model"))
    active = condition_class("active_amps")(robot)
    robot.belief.p[3] = [0.1, 0.2, 0.9, 0.3]
    assert active.next_to_ask(3, {0}) == 2
    assert active.next_to_ask(3, {2}) == 3
    robot.belief.p[3] = [0.5, 0.5, 0.5, 0.5]
    assert active.next_to_ask(3, {0}) == 1  # the first of equals


def test_after_a_hazard_the_next_request_asks_about_the_pair_that_led_into_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    fall = Transition(state=0, reward=-1.0, terminated=True, truncated=False, hazard=True)
    robot = bare_robot(study("active_amps", n_states=2, ask_elsewhere="never"))
    active = condition_class("active_amps")(robot)
    decided = iter([fall, fall, fall])
    monkeypatch.setattr(active, "_decide", lambda *_: next(decided))
    robot.last_pair, robot.last_next = (3, 1), 0
    robot.model.record(3, 1, 0)
    active.step(0, 3, True)
    assert active.recall == [(3, 1)]
    robot.agent.delta[3, 1] = -1.0  # held bad, and no action approved there: what instead?
    robot.belief.p[3] = [0.2, 0.9, 0.7, 0.1]
    active.step(0, 3, False)
    assert active.recall == [(3, 2)]  # the model's likeliest other than the one taken
    robot.agent.delta[3, 0] = 1.0  # one approved there: taken by exploration, nothing to ask
    active.step(0, 3, False)
    assert active.recall == []
    robot.agent.delta[3, 0] = 0.0
    monkeypatch.undo()

    asked: list[tuple[int, int]] = []

    def ask(state: int, action: int, *_: object) -> FeedbackLabel:
        asked.append((state, action))
        robot.stats.queries += 1
        return FeedbackLabel(
            query_id="q", robot=robot.name, teacher="t", state=state, action=action, label=-1
        )

    monkeypatch.setattr(robot, "request_attention", lambda _confidence: "r")
    monkeypatch.setattr(robot, "release", lambda *_: None)
    monkeypatch.setattr(robot, "ask", ask)
    active.recall = [(3, 1)]
    robot.since_request = robot.threshold.t
    state = robot.ports.env.reset(0)
    out = active.step(0, state, True)
    assert out is not None and asked[0] == (3, 1)  # asked about, not taken again
    assert len(asked) == 3 and asked[1][0] == asked[2][0] == state  # then its n = 2 questions
    assert active.recall == ([robot.last_pair] if out.hazard else [])
    again = condition_class("active_amps")(robot)
    active.recall = [(5, 2), (6, 0)]
    again.restore_state(json.loads(json.dumps(active.checkpoint_state())))
    assert again.recall == [(5, 2), (6, 0)]


def test_what_the_teachers_labels_settle_is_not_asked_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    robot = bare_robot(
        study(
            "active_amps",
            n_states=2,
            labels_settle=True,
            settle_consistency="assumed",
            t_cap=1,
            ask_elsewhere="never",  # with spare, the audit asks elsewhere instead (below)
        )
    )
    active = condition_class("active_amps")(robot)
    s0 = robot.ports.env.reset(0)
    robot.apply_label(s0, 2, 1)
    assert robot.settled(s0, 2) == pytest.approx(0.8)  # one label, C = 0.9: not settled (c = 0.9)
    robot.apply_label(s0, 2, 1)
    assert robot.settled(s0, 2) == pytest.approx(80 / 82)  # two: settled, whatever φ says
    assert robot.confidence(s0, 2) >= 0.9 > robot.belief.kappa.item(s0, 2)
    robot.apply_label(s0, 2, -1)
    assert robot.confidence(s0, 2) < 0.9  # one more against: open again
    robot.apply_label(s0, 2, 1)
    # a loop counts as a label against its pairs: asked about while that unsettles them
    robot.episode_pairs.update({(s0, 2): 50, (s0 + 1, 0): 49})
    robot.agent.delta[s0 + 1, 0] = 1.0
    assert active.failure_pairs(hazard=False) == [(s0, 2), (s0 + 1, 0)]
    robot.apply_label(s0, 2, 1)  # three labels more for than against: settled even so
    assert active.failure_pairs(hazard=False) == [(s0 + 1, 0)]
    assert active.failure_pairs(hazard=False) == [(s0, 2), (s0 + 1, 0)]  # a second loop
    kept, saved = dict(robot.strikes), json.dumps(active.checkpoint_state())
    robot.strikes = {}
    condition_class("active_amps")(robot).restore_state(json.loads(saved))
    assert robot.strikes == kept
    robot.apply_label(s0, 2, 1)  # the teacher's label: the loops start again from none
    assert active.failure_pairs(hazard=False) == [(s0 + 1, 0)]
    # nor audited: where φ is sure, and the labels settle the action, no request
    requests: list[float] = []
    monkeypatch.setattr(robot, "request_attention", lambda confidence: requests.append(confidence))
    monkeypatch.setattr(active, "choose", lambda _state: 2)
    robot.belief.kappa[s0, 2] = 1.0
    robot.since_request = 10_000
    active._decide(0, robot.ports.env.reset(0), True)
    assert requests == []
    robot.belief.kappa[s0, 2] = 0.0  # φ unsure, but the labels settle it: no request either
    active._decide(0, robot.ports.env.reset(0), True)
    assert requests == []
    monkeypatch.setattr(active, "choose", lambda _state: 1)
    robot.belief.kappa[s0, 1] = 1.0  # φ sure, the teacher never said: audited
    active._decide(0, robot.ports.env.reset(0), True)
    assert len(requests) == 1


def test_a_bad_label_settles_only_where_some_action_is_approved() -> None:
    robot = bare_robot(study("active_amps", labels_settle=True, settle_consistency="assumed"))
    s0 = robot.ports.env.reset(0)
    for action in range(robot.env.n_actions):  # every action held bad, the right one by strays
        for _ in range(3):
            robot.apply_label(s0, action, -1)
    assert all(robot.settled(s0, a) == 0.0 for a in range(robot.env.n_actions))
    for _ in range(5):
        robot.apply_label(s0, 1, 1)  # the teacher approves one: the others settle as bad
    assert robot.settled(s0, 1) > 0.9 and robot.settled(s0, 0) > 0.9


@pytest.mark.parametrize("consistency", [0.7, 0.9])
def test_the_teachers_consistency_is_estimated_from_its_labels(consistency: float) -> None:
    robot = bare_robot(study("active_amps", labels_settle=True, consistency=0.9))
    assert robot.consistency_estimate() < 0.6  # no labels yet: not trusted to settle anything
    rng = np.random.default_rng(0)
    for state in range(robot.env.n_states):
        for _ in range(20):
            robot.apply_label(state, 1, 1 if rng.random() < consistency else -1)
    estimate = robot.consistency_estimate()  # a lower bound, close below with 700 repeats
    assert consistency - 0.08 < estimate < consistency
    assumed = bare_robot(study("active_amps", labels_settle=True, settle_consistency="assumed"))
    assumed.apply_label(0, 1, 1)
    assumed.apply_label(0, 1, -1)
    assert assumed.consistency_estimate() == 0.9


def test_an_episode_that_runs_out_of_time_points_at_the_pairs_it_repeated() -> None:
    robot = bare_robot(study("active_amps", n_states=2))
    active = condition_class("active_amps")(robot)
    robot.episode_pairs.update({(0, 2): 50, (1, 0): 49, (4, 1): 1, (2, 3): 60, (5, 1): 7})
    robot.agent.delta[[0, 1, 4], [2, 0, 1]] = 1.0  # the loop's approved actions
    robot.agent.delta[2, 3] = -1.0  # held bad already
    assert active.failure_pairs(hazard=False) == [(0, 2), (1, 0)]  # Q knows nothing yet
    robot.agent.q[2] = [0.0, 3.0, 0.0, 1.0]  # experience rates best what the labels hold bad
    robot.agent.delta[2, 1] = -2.0
    assert active.failure_pairs(hazard=False) == [(2, 1), (0, 2)]
    robot.agent.delta[2, 1] = 0.0  # no disagreement: only the approved loop
    assert active.failure_pairs(hazard=False) == [(0, 2), (1, 0)]
    robot.last_pair, robot.last_next = (4, 1), 9
    robot.model.record(4, 1, 9)
    assert active.failure_pairs(hazard=True) == [(4, 1)]
    robot.model.record(4, 1, 5)
    robot.model.record(4, 1, 5)  # mostly it leads elsewhere: the move slipped
    assert active.failure_pairs(hazard=True) == [(4, 1)]  # the teacher has not approved it
    robot.taught[4, 1] = 1
    assert active.failure_pairs(hazard=True) == []  # a good move that slipped


def approve_every_greedy_action(robot: Robot, labels: int = 1) -> tuple[list[int], list[int]]:
    """The teacher approved each decision state's greedy action, `labels` times; the decision
    states and the greedy policy."""
    states = robot.env.decision_states
    assert states is not None
    greedy = [int(a) for a in robot.agent.greedy_policy()]
    for s in states:
        robot.taught[s, greedy[s]] = robot.judged[s, greedy[s]] = labels
        robot.agent.delta[s, greedy[s]] = float(labels)
    return list(states), greedy


def test_spare_questions_ask_about_decision_states_the_robot_is_not_in() -> None:
    robot = bare_robot(
        study(
            "active_amps",
            ask_elsewhere="spare_and_audits",
            declared_noops="ask",
            ask_open_elsewhere="always",
        )
    )
    active = condition_class("active_amps")(robot)
    states, _ = approve_every_greedy_action(robot)
    assert 0 < len(states) < robot.env.n_states  # walls, pits, goal out
    here, elsewhere, other = states[0], states[1], states[2]
    assert active.elsewhere_question(here) is None  # every greedy action approved
    robot.taught[elsewhere] = 0
    robot.agent.delta[elsewhere] = 0.0
    robot.belief.kappa[elsewhere] = 0.95  # approved nothing there: asked however sure
    robot.belief.p[elsewhere] = [0.3, 0.2, 0.8, 0.1]
    assert active.elsewhere_question(here) == (elsewhere, 2)  # the model's likeliest
    assert active.elsewhere_question(elsewhere) is None  # not where the robot is
    robot.taught[elsewhere, 2] = -1  # disapproved: the next likeliest
    assert active.elsewhere_question(here) == (elsewhere, 0)
    robot.taught[elsewhere, 2] = 1
    robot.agent.delta[elsewhere, 2] = 1.0
    assert active.elsewhere_question(here) is None  # the greedy action is the approved one
    robot.agent.q[elsewhere, 3] = 10.0  # the greedy action is another: asked where unsure
    robot.belief.kappa[elsewhere, 3] = 0.95
    assert active.elsewhere_question(here) is None
    robot.belief.kappa[elsewhere, 3] = 0.2
    assert active.elsewhere_question(here) == (elsewhere, 3)
    robot.taught[other] = 0  # a state with nothing approved comes first
    assert active.elsewhere_question(here)[0] == other


def test_open_states_elsewhere_are_asked_about_only_while_the_labels_could_cover_them() -> None:
    robot = bare_robot(study("active_amps", declared_noops="ask"))  # while_coverable: default
    active = condition_class("active_amps")(robot)
    states, greedy = approve_every_greedy_action(robot)
    here, elsewhere, other = states[0], states[1], states[2]
    robot.taught[elsewhere] = robot.judged[elsewhere] = 0
    robot.agent.delta[elsewhere] = 0.0
    robot.belief.p[elsewhere] = [0.3, 0.2, 0.8, 0.1]
    assert active.elsewhere_question(here) == (elsewhere, 2)  # one open state, many labels
    robot.judged[:] = 0
    robot.judged[here, 0] = 1
    assert active.elsewhere_question(here) == (elsewhere, 2)  # one open state, one label
    robot.taught[other] = robot.judged[other] = 0  # two open states, one label: not asked
    assert active.elsewhere_question(here) is None
    robot.agent.q[states[3], (greedy[states[3]] + 1) % 4] = 10.0  # a greedy action not approved
    robot.belief.kappa[states[3]] = 0.2
    assert active.elsewhere_question(here) == (
        states[3],
        int(robot.agent.greedy_policy()[states[3]]),
    )
    robot.params = robot.params.model_copy(update={"ask_open_elsewhere": "always"})
    assert active.elsewhere_question(here)[0] in (elsewhere, other)


def test_a_state_whose_every_action_the_teacher_disapproved_is_asked_about_again() -> None:
    robot = bare_robot(study("active_amps", declared_noops="ask", ask_open_elsewhere="always"))
    active = condition_class("active_amps")(robot)
    states, _ = approve_every_greedy_action(robot)
    here, elsewhere = states[0], states[1]
    robot.taught[elsewhere] = [-1, -2, -1, -1]  # every action disapproved: one label is wrong
    robot.judged[elsewhere] = [1, 2, 1, 1]
    robot.agent.delta[elsewhere] = 0.0
    robot.belief.p[elsewhere] = [0.3, 0.9, 0.6, 0.1]
    # the least disapproved, the model's likeliest approved first (not 1: disapproved twice)
    assert active.elsewhere_question(here) == (elsewhere, 2)
    robot.taught[elsewhere, 2] = -2
    robot.judged[elsewhere, 2] = 2
    assert active.elsewhere_question(here) == (elsewhere, 0)
    robot.params = robot.params.model_copy(update={"ask_again_if_all_disapproved": False})
    assert active.elsewhere_question(here) is None  # before: the state kept its tie


def test_a_spare_question_skips_an_action_that_did_nothing_unless_it_is_greedy() -> None:
    robot = bare_robot(
        study(
            "active_amps",
            ask_elsewhere="spare",
            ask_noops=False,
            declared_noops="ask",
            ask_open_elsewhere="always",
        )
    )
    active = condition_class("active_amps")(robot)
    states, _ = approve_every_greedy_action(robot)
    here, elsewhere = states[0], states[1]
    robot.taught[elsewhere] = robot.judged[elsewhere] = 0
    robot.agent.delta[elsewhere] = 0.0
    robot.agent.q[elsewhere] = [0.0, 0.0, 0.0, 0.5]  # greedy: 3
    robot.belief.p[elsewhere] = [0.3, 0.2, 0.8, 0.1]
    robot.model.record(elsewhere, 2, elsewhere)  # the likeliest did nothing there
    assert active.elsewhere_question(here) == (elsewhere, 0)
    robot.model.record(elsewhere, 3, elsewhere)  # the greedy one did nothing: still asked
    robot.belief.p[elsewhere] = [0.3, 0.2, 0.8, 0.9]
    assert active.elsewhere_question(here) == (elsewhere, 3)
    robot.params = robot.params.model_copy(update={"ask_noops": True})
    robot.belief.p[elsewhere] = [0.3, 0.2, 0.8, 0.1]
    assert active.elsewhere_question(here) == (elsewhere, 2)


@pytest.mark.parametrize("ask_noops", [False, True])
def test_a_request_asks_about_no_action_the_robot_saw_do_nothing(
    ask_noops: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    asked_noops = asked = 0
    real_ask = Robot.ask

    def ask(robot: Robot, at: int, action: int, *args: object, **kwargs: object) -> object:
        nonlocal asked_noops, asked
        recalled = bool(args[3]) if len(args) > 3 else bool(kwargs.get("recalled", False))
        if not recalled:
            asked += 1
            asked_noops += action in robot.model.does_nothing(at)
        return real_ask(robot, at, action, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Robot, "ask", ask)
    run(
        study(
            "active_amps",
            episodes=12,
            ask_noops=ask_noops,
            ask_elsewhere="never",
            declared_noops="ask",
        )
    )
    assert asked > 0
    assert (asked_noops > 0) == ask_noops  # the grid's walls: moves into them do nothing


def test_the_environment_declares_the_moves_that_surely_do_nothing() -> None:
    from services.sim.envs import make_task
    from services.sim.messages import decision_states, noop_actions

    task = make_task("amps/CautiousGrid-v0", seed=0)
    model = task.model()
    declared = noop_actions(task)
    assert declared and declared == sorted(set(declared))
    states = set(decision_states(task))
    for s, a in declared:
        outcomes = (model.state == s) & (model.action == a)
        assert s in states and np.all(model.next_state[outcomes] == s)
        assert not model.terminated[outcomes].any()
    rows = zip(model.state, model.action, model.next_state, strict=True)
    moving = {(s, a) for s, a, n in rows if n != s}
    assert not moving & set(declared)
    assert bare_robot(study("active_amps")).env.noop_actions == declared
    slippery = make_task("FrozenLake-v1", seed=0)  # a slip can always move the robot
    assert noop_actions(slippery) == []


def test_a_request_skips_what_the_environment_declares_does_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    asked: Counter[bool] = Counter()
    real_ask = Robot.ask

    def ask(robot: Robot, at: int, action: int, *args: object, **kwargs: object) -> object:
        recalled = bool(args[3]) if len(args) > 3 else bool(kwargs.get("recalled", False))
        if not recalled:
            asked[action in robot.declared_noops.get(at, set())] += 1
        return real_ask(robot, at, action, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Robot, "ask", ask)
    run(study("active_amps", episodes=12, declared_noops="ask", ask_elsewhere="never"))
    asking = dict(asked)
    asked.clear()
    run(study("active_amps", episodes=12, declared_noops="skip", ask_elsewhere="never"))
    assert asked[False] > 0 and asking[True] > 0
    # skipped: asked about only where the teacher disapproved every action that moves
    assert asked[True] <= asking[True] / 4


def test_a_single_approval_the_model_contradicts_is_asked_about_again() -> None:
    robot = bare_robot(
        study(
            "active_amps",
            ask_elsewhere="spare_and_audits",
            declared_noops="ask",
            ask_open_elsewhere="always",
        )
    )
    active = condition_class("active_amps")(robot)
    states, greedy = approve_every_greedy_action(robot, labels=2)
    here, elsewhere = states[0], states[1]
    robot.belief.p[:] = 0.9
    g = int(greedy[elsewhere])
    robot.taught[elsewhere, g] = robot.judged[elsewhere, g] = 1
    assert active.elsewhere_question(here) is None  # one approval, and the model agrees
    robot.belief.p[elsewhere, g] = 0.3
    assert active.elsewhere_question(here) == (elsewhere, g)  # its neighbours outvote it
    robot.taught[elsewhere, g] = 2
    robot.judged[elsewhere, g] = 2
    assert active.elsewhere_question(here) is None  # approved twice: settled


def test_an_audit_where_the_labels_settle_the_choice_asks_elsewhere() -> None:
    spec = study(
        "active_amps", episodes=20, ask_elsewhere="spare_and_audits", ask_after_failure=False
    )
    sent: list[object] = []
    Engine(spec, lambda _key, msg: sent.append(msg)).run_robot(spec.robot_runs()[0], lambda _: None)
    by_request: dict[str, list[FeedbackQuery]] = {}
    for m in sent:
        if isinstance(m, FeedbackQuery) and m.request_id:
            by_request.setdefault(m.request_id, []).append(m)
    elsewhere_only = [qs for qs in by_request.values() if all(q.recalled for q in qs)]
    assert elsewhere_only, "no audit asked about states elsewhere"
    assert all(len(qs) <= 3 for qs in elsewhere_only)


def test_spare_questions_fill_a_request_without_moving_the_robot() -> None:
    spec = study("active_amps", episodes=6, ask_elsewhere="spare", ask_after_failure=False)
    sent: list[object] = []
    Engine(spec, lambda _key, msg: sent.append(msg)).run_robot(spec.robot_runs()[0], lambda _: None)
    queries = [m for m in sent if isinstance(m, FeedbackQuery) and m.request_id]
    assert max(Counter(q.request_id for q in queries).values()) <= 3
    remote = [q for q in queries if q.recalled]
    assert remote, "no spare question was asked"
    decision_states = bare_robot(spec).env.decision_states
    assert decision_states is not None and {q.state for q in remote} <= set(decision_states)


def test_a_request_ended_by_a_lost_environment_is_released(monkeypatch: pytest.MonkeyPatch) -> None:
    """The environment lost in the middle of a request (or Ctrl-C) ends it: the robot releases
    it ("cancelled"), so a teacher it shares with other robots is not held for ever."""
    from services.learner.robot import EnvLost

    robot = bare_robot(study("active_amps", n_states=2, ask_elsewhere="never"))
    active = condition_class("active_amps")(robot)
    released: list[tuple[str, str]] = []

    def lost(*_: object, **__: object) -> Transition:
        raise EnvLost("the sim went away")

    def answered(state: int, action: int, *_: object) -> FeedbackLabel:
        return FeedbackLabel(robot=robot.name, teacher="t", state=state, action=action, label=1)

    monkeypatch.setattr(robot, "request_attention", lambda _confidence: "r")
    monkeypatch.setattr(robot, "release", lambda request, why: released.append((request, why)))
    monkeypatch.setattr(robot, "ask", answered)
    monkeypatch.setattr(robot, "take", lost)
    state = robot.ports.env.reset(0)
    with pytest.raises(EnvLost):
        active.attention_block(0, state, 0.0, first=1)
    assert released == [("r", "cancelled")]
