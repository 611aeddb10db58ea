"""The protocol's JSON Schema (`amps protocol --json-schema`, docs/protocol.schema.json): it is a
valid 2020-12 schema, the messages of a real study's store are valid against it, and a payload
with a wrong type tag or without a required field is not."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from jsonschema import Draft202012Validator

from amps import cli
from amps.inprocess import Engine, StoreWriter
from schemas import ALL_MESSAGES, PROTOCOL_VERSION, decode_any, encode
from schemas.messages import FeedbackLabel
from schemas.reference import WHERE, protocol_json_schema_text
from schemas.study import parse_study
from services.recorder.store import ALIVE_JOIN, ALIVE_LEAVE, LABELS_REFUSED, STORE_NAME, Store
from tests.test_schemas import EXAMPLES

ROOT = Path(__file__).resolve().parents[1]
NOT_MESSAGES = {ALIVE_JOIN, ALIVE_LEAVE, LABELS_REFUSED}
"""Rows of the store that record something other than a protocol message."""


@pytest.fixture(scope="module")
def validator() -> Draft202012Validator:
    """A validator of the shipped file (the test of test_schemas.py keeps it in sync)."""
    schema = json.loads((ROOT / "docs" / "protocol.schema.json").read_text(encoding="utf-8"))
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema, format_checker=Draft202012Validator.FORMAT_CHECKER)


@pytest.fixture(scope="module")
def stored_payloads(tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[tuple[str, str]]]:
    """(type, payload) of every row of a small study's store: a Q-learning, an AMPS and an
    Active AMPS robot with the oracle and the feedback model, run by the in-process engine (the
    very cores the services run, no bus; the store `amps report` reads). About 450 messages:
    enough of each kind, few enough to validate in a second or two."""
    spec = parse_study(
        {
            "study": {"id": "schema", "episodes": 4, "seed": 3},
            "teacher": {
                "policy": "cautious",
                "consistency": 0.9,
                "present_actions": 20,
                "away_actions": 20,
            },
            "learner": {"values_every": 10},
            "trainer": {"classifier": "knn"},
            "robots": [{"condition": c} for c in ("q_learning", "amps", "active_amps")],
        }
    )
    path = tmp_path_factory.mktemp("study") / STORE_NAME
    writer = StoreWriter(path, spec.study.id)
    engine = Engine(spec, writer)
    try:
        for run in spec.robot_runs():
            engine.run_robot(run, lambda _summary: None)
    finally:
        writer.close()
    with Store.open_readonly(path) as store:
        rows = store.rows("SELECT type, payload FROM messages ORDER BY seq")
    yield [(row["type"], row["payload"]) for row in rows]


def test_the_schema_has_one_entry_per_message_in_the_references_order(
    validator: Draft202012Validator,
) -> None:
    schema: Any = validator.schema
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert PROTOCOL_VERSION in schema["$id"] and PROTOCOL_VERSION in schema["title"]
    refs = [entry["$ref"] for entry in schema["oneOf"]]
    assert refs == [f"#/$defs/{cls.__name__}" for cls in ALL_MESSAGES]
    assert set(schema["discriminator"]["mapping"]) == set(WHERE)
    for cls in ALL_MESSAGES:
        entry = schema["$defs"][cls.__name__]
        assert entry["properties"]["type"]["const"] == cls.model_fields["type"].default


def test_amps_protocol_json_schema_prints_it_or_writes_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["protocol", "--json-schema"]) == 0
    assert capsys.readouterr().out == protocol_json_schema_text()
    out = tmp_path / "protocol.schema.json"
    assert cli.main(["protocol", "--json-schema", "--out", str(out)]) == 0
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert out.read_text(encoding="utf-8") == protocol_json_schema_text()


def test_every_message_of_a_real_studys_store_is_valid(
    validator: Draft202012Validator, stored_payloads: list[tuple[str, str]]
) -> None:
    checked: dict[str, int] = {}
    for kind, payload in stored_payloads:
        if kind in NOT_MESSAGES:
            continue
        data = json.loads(payload)
        errors = [e.message for e in validator.iter_errors(data)]
        assert not errors, f"a stored {kind} is not valid: {errors[:3]}"
        assert decode_any(payload.encode()).type == kind  # type: ignore[attr-defined]
        checked[kind] = checked.get(kind, 0) + 1
    # what this study makes: its robots' life, the teacher's part, attention, the model
    assert set(checked) >= {
        "robot.status",
        "robot.episode",
        "teacher.policy",
        "feedback.query",
        "feedback.label",
        "attention.request",
        "attention.grant",
        "attention.release",
        "trainer.predictions",
    }, checked
    assert sum(checked.values()) > 100


def test_an_example_of_every_message_is_valid(validator: Draft202012Validator) -> None:
    assert {type(m) for m in EXAMPLES} == set(ALL_MESSAGES)
    for message in EXAMPLES:
        data = json.loads(encode(message))
        errors = [e.message for e in validator.iter_errors(data)]
        assert not errors, f"{type(message).__name__}: {errors[:3]}"


def label_payload() -> dict[str, Any]:
    label = FeedbackLabel(robot="r0", teacher="oracle", state=1, action=0, label=1)
    data: dict[str, Any] = json.loads(encode(label))
    return data


def test_a_wrong_or_missing_tag_or_a_missing_field_is_invalid(
    validator: Draft202012Validator,
) -> None:
    assert validator.is_valid(label_payload())
    newer = {**label_payload(), "protocol": "1.9", "something_new": [1, 2]}
    assert validator.is_valid(newer)  # a later minor version's extra field is ignored

    for tag in ("feedback.lable", "teacher.status", "", None, 3):
        assert not validator.is_valid({**label_payload(), "type": tag}), tag
    untagged = label_payload()
    del untagged["type"]
    assert not validator.is_valid(untagged)
    for field in ("robot", "teacher", "state", "action", "label"):
        lacking = label_payload()
        del lacking[field]
        assert not validator.is_valid(lacking), field
    for field, value in (("state", -1), ("label", 2), ("robot", "-lead"), ("delay_actions", 1.5)):
        assert not validator.is_valid({**label_payload(), field: value}), field
    assert not validator.is_valid([label_payload()])
