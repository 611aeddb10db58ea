"""The wire contract: every message round-trips, versions are checked, the reference is current."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from schemas import (
    ALL_MESSAGES,
    PROTOCOL_VERSION,
    DecodeError,
    Keys,
    ProtocolVersionError,
    decode,
    decode_any,
    encode,
)
from schemas.keys import InvalidIdError, check_id
from schemas.messages import (
    AttentionGrant,
    AttentionRelease,
    AttentionRequest,
    DistractorAnswer,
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
    EpisodeSummary,
    ErrorReply,
    FeatureTable,
    FeedbackLabel,
    FeedbackPredictions,
    FeedbackQuery,
    FleetItem,
    FleetLog,
    FleetLogRequest,
    FleetProgress,
    LabelsReply,
    LabelsRequest,
    Message,
    ModelReport,
    Receipt,
    ReceiptRequest,
    RejectedPayload,
    RobotClock,
    RobotStatus,
    StepEvent,
    TakenLabels,
    TeacherPolicy,
    TeacherPolicyRequest,
    TeacherStatus,
    ValueSnapshot,
)
from schemas.reference import protocol_json_schema_text, protocol_markdown

ROOT = Path(__file__).resolve().parents[1]

EXAMPLES: list[Message] = [
    EnvDescribeRequest(robot="r0", env_id="CliffWalking-v1", env_kwargs={"a": 1}, seed=3),
    EnvDescription(
        robot="r0",
        env_id="CliffWalking-v1",
        n_states=2,
        n_actions=2,
        action_names=["l", "r"],
        feature_names=["x"],
        features=[[0.0], [1.0]],
        states_listable=True,
        start_states=[0],
        max_episode_steps=10,
    ),
    EnvResetRequest(robot="r0", seed=1),
    EnvResetReply(robot="r0", state=0),
    EnvStepRequest(robot="r0", action=1),
    EnvStepReply(robot="r0", state=1, reward=-1.0, terminated=False, truncated=False, hazard=True),
    EnvRenderRequest(robot="r0", state=1),
    EnvRender(robot="r0", state=1, text="S..G", image_png_base64=None),
    EnvModelRequest(robot="r0"),
    EnvModel(
        robot="r0",
        n_states=2,
        n_actions=1,
        state=[0, 1],
        action=[0, 0],
        prob=[1.0, 1.0],
        next_state=[1, 1],
        reward=[-1.0, 0.0],
        terminated=[True, True],
        hazard=[False, False],
        start_states=[0],
    ),
    StepEvent(
        robot="r0",
        episode=0,
        step=0,
        total_steps=1,
        state=0,
        action=1,
        reward=-1.0,
        next_state=1,
        terminated=False,
        truncated=False,
    ),
    EpisodeSummary(
        robot="r0",
        condition="q_learning",
        episode=0,
        episodes_total=5,
        return_=-3.5,
        steps=4,
        total_steps=4,
        hazards=0,
        terminated=True,
        queries=4,
        labels_positive=3,
        labels_negative=1,
        greedy_policy=[0, 1],
        wall_time_s=0.01,
    ),
    RobotStatus(robot="r0", phase="done", episodes_done=5, episodes_total=5),
    FeedbackQuery(robot="r0", episode=0, step=2, total_steps=2, state=1, action=0),
    FeedbackLabel(robot="r0", teacher="oracle", state=1, action=0, label=-1, query_id="q"),
    LabelsRequest(robot="r0", since=0.0),
    LabelsReply(
        robot="r0",
        teacher="oracle",
        labels=[FeedbackLabel(robot="r0", teacher="oracle", state=1, action=0, label=1)],
    ),
    ReceiptRequest(robot="r0"),
    Receipt(collector="recorder", robot="r0", episodes=[0, 1, 2], labels_missing=["l1"]),
    TakenLabels(
        robot="r0",
        labels=[FeedbackLabel(robot="r0", teacher="oracle", state=1, action=0, label=1)],
    ),
    AttentionRequest(robot="r0", n_states=2, confidence=0.3, total_steps=10, wait_s=5.0),
    AttentionGrant(request_id="x", robot="r0", teacher="oracle"),
    AttentionRelease(request_id="x", robot="r0", by="r0", reason="expired"),
    TeacherStatus(teacher="oracle", present=False, queue_length=2),
    RobotClock(robot="r0", fleet_time=45, total_steps=40),
    FleetProgress(teacher="oracle", robots=["r0", "r1"], progress=[45, None], labels=[3, 5]),
    FleetLogRequest(),
    FleetLog(
        teacher="oracle",
        robots=["r0"],
        items=[
            FleetItem(
                robot="r0",
                kind="request",
                arrival=10,
                confidence=0.2,
                order=0,
                item_id="x",
                outcome="granted",
                decided=12,
                answers=2,
                ended=30,
            )
        ],
        teacher_actions=18,
        fleet_actions=60,
    ),
    TeacherPolicyRequest(robot="r0"),
    TeacherPolicy(
        robot="r0",
        teacher="oracle",
        kind="cautious",
        approved=[[0], [0, 1]],
        path=[0, 1],
        relevant_states=[0],
        expected_return=-1.0,
    ),
    DistractorAnswer(
        teacher="t",
        problem="37 + 48",
        expected=85,
        answer=85,
        correct=True,
        started_at=1.0,
        answered_at=4.0,
        teaching_s=1.0,
        time_on_task_s=2.0,
    ),
    FeatureTable(robot="r0", n_actions=2, feature_names=["x"], features=[[0.0], [1.0]]),
    ValueSnapshot(robot="r0", seq=3, total_steps=30, values=[0.5, -1.0], known_states=[0]),
    FeedbackPredictions(
        robot="r0",
        trainer="trainer",
        seq=1,
        values_seq=3,
        labels_used=4,
        classifier="svm",
        p=[[0.5, 0.7], [0.1, 0.9]],
        kappa=[[0.0, 0.4], [0.8, 0.8]],
    ),
    ModelReport(
        robot="r0",
        trainer="trainer",
        labels_used=4,
        accuracy=0.9,
        brier=0.1,
        ece=0.05,
        confident_share=0.5,
        threshold=0.8,
        fit_ms=12.0,
    ),
    ErrorReply(code="unknown_robot", message="no such robot"),
    RejectedPayload(service="sim/sim", key="k", reason="bad", rejected_total=1),
]


def test_every_message_type_has_an_example() -> None:
    assert {type(m) for m in EXAMPLES} == set(ALL_MESSAGES)


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(message: Message) -> None:
    data = encode(message)
    assert decode(data, type(message)) == message
    assert decode_any(data) == message
    assert json.loads(data)["protocol"] == PROTOCOL_VERSION


@pytest.mark.parametrize("cls", ALL_MESSAGES, ids=lambda c: c.__name__)
def test_every_field_is_documented(cls: type[Message]) -> None:
    for name, info in cls.model_fields.items():
        assert info.description, f"{cls.__name__}.{name} has no docstring"


def test_ids_are_unique() -> None:
    a = FeedbackLabel(robot="r", teacher="t", state=0, action=0, label=1)
    b = FeedbackLabel(robot="r", teacher="t", state=0, action=0, label=1)
    assert a.label_id != b.label_id


def test_another_major_version_is_a_clear_error() -> None:
    version = f'"{PROTOCOL_VERSION}"'.encode()
    data = encode(EnvStepRequest(robot="r0", action=1)).replace(version, b'"2.3"')
    with pytest.raises(ProtocolVersionError, match=r"protocol 2\.3"):
        decode(data, EnvStepRequest)
    with pytest.raises(ProtocolVersionError):
        decode_any(data)


def test_a_newer_minor_version_with_extra_fields_is_understood() -> None:
    raw = json.loads(encode(EnvStepRequest(robot="r0", action=1)))
    raw.update(protocol="1.9", something_new=42)
    assert decode(json.dumps(raw).encode(), EnvStepRequest).action == 1


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xff\xfe", b"null", b"[1,2]", b"{}", b'{"protocol": "1.0"}', b'{"protocol": 1}'],
)
def test_garbage_is_a_decode_error(payload: bytes) -> None:
    with pytest.raises(DecodeError):
        decode(payload, EnvStepRequest)
    with pytest.raises(DecodeError):
        decode_any(payload)


def test_wrong_type_tag_is_refused() -> None:
    with pytest.raises(DecodeError):
        decode(encode(EnvResetRequest(robot="r0")), EnvStepRequest)


def test_nan_is_refused() -> None:
    data = encode(EnvStepReply(robot="r", state=0, reward=1.0, terminated=False, truncated=False))
    with pytest.raises(DecodeError):
        decode(data.replace(b"1.0,", b"NaN,", 1), EnvStepReply)


def test_keys_carry_study_and_robot() -> None:
    k = Keys("s1")
    assert k.sim("r0", "step") == "amps/s1/sim/r0/step"
    assert k.label("oracle", "r0") == "amps/s1/teacher/oracle/label/r0"
    assert k.query("r0") == "amps/s1/robot/r0/query"
    assert k.alive("sim", "sim") == "amps/s1/alive/sim/sim"


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "$y", "-lead", "a" * 65, "sp ace"])
def test_bad_ids_are_refused(bad: str) -> None:
    with pytest.raises(InvalidIdError):
        check_id(bad)
    with pytest.raises(InvalidIdError):
        Keys(bad)


def test_protocol_reference_is_in_sync() -> None:
    committed = (ROOT / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert committed == protocol_markdown(), (
        "docs/protocol.md is stale: run `amps protocol --out docs/protocol.md`"
    )


def test_protocol_json_schema_is_in_sync() -> None:
    committed = (ROOT / "docs" / "protocol.schema.json").read_text(encoding="utf-8")
    assert committed == protocol_json_schema_text(), (
        "docs/protocol.schema.json is stale: run "
        "`amps protocol --json-schema --out docs/protocol.schema.json`"
    )


def test_a_wrong_type_tag_is_named_as_the_fault() -> None:
    label = encode(FeedbackLabel(robot="r0", teacher="oracle", state=1, action=0, label=1))
    with pytest.raises(DecodeError, match=r"a 'feedback\.label' message where a 'teacher\.status'"):
        decode(label, TeacherStatus)
    with pytest.raises(DecodeError, match=r"unknown type tag 'feedback\.lable'"):
        decode(label.replace(b"feedback.label", b"feedback.lable"), FeedbackLabel)
