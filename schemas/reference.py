"""The protocol reference, generated from the message models (`amps protocol`): the Markdown
of `docs/protocol.md` and the JSON Schema of `docs/protocol.schema.json`, from the same list of
messages (`ALL_MESSAGES`)."""

from __future__ import annotations

import inspect
import json
import textwrap
from typing import Any

from pydantic.json_schema import GenerateJsonSchema

from schemas.codec import _ANY as ANY_MESSAGE
from schemas.keys import Keys
from schemas.messages import ALL_MESSAGES, Message
from schemas.version import PROTOCOL_VERSION

KEYS = Keys("STUDY")
ROBOT, TEACHER = "ROBOT", "TEACHER"

WHERE: dict[str, tuple[str, str]] = {
    "env.describe.request": (KEYS.sim(ROBOT, "describe"), "learner → sim (query)"),
    "env.description": (KEYS.sim(ROBOT, "describe"), "sim → learner (reply)"),
    "env.reset.request": (KEYS.sim(ROBOT, "reset"), "learner → sim (query)"),
    "env.reset.reply": (KEYS.sim(ROBOT, "reset"), "sim → learner (reply)"),
    "env.step.request": (KEYS.sim(ROBOT, "step"), "learner → sim (query)"),
    "env.step.reply": (KEYS.sim(ROBOT, "step"), "sim → learner (reply)"),
    "env.render.request": (KEYS.sim(ROBOT, "render"), "any → sim (query)"),
    "env.render": (KEYS.sim(ROBOT, "render"), "sim → asker (reply)"),
    "env.model.request": (KEYS.sim(ROBOT, "model"), "oracle → sim (query)"),
    "env.model": (KEYS.sim(ROBOT, "model"), "sim → oracle (reply)"),
    "robot.step": (KEYS.step_event(ROBOT), "learner publishes"),
    "robot.episode": (KEYS.episode(ROBOT), "learner publishes"),
    "robot.status": (KEYS.robot_status(ROBOT), "learner publishes"),
    "feedback.query": (KEYS.query(ROBOT), "learner publishes"),
    "feedback.label": (KEYS.label(TEACHER, ROBOT), "teacher publishes"),
    "feedback.labels.request": (KEYS.labels_given(TEACHER, ROBOT), "learner → teacher (query)"),
    "feedback.labels": (KEYS.labels_given(TEACHER, ROBOT), "teacher → learner (reply)"),
    "attention.request": (KEYS.attention_request(ROBOT), "learner publishes"),
    "attention.grant": (KEYS.grant(TEACHER, ROBOT), "teacher publishes"),
    "attention.release": (KEYS.attention_release(ROBOT), "learner or teacher publishes"),
    "teacher.status": (KEYS.teacher_status(TEACHER), "teacher publishes"),
    "teacher.policy.request": (KEYS.teacher_policy(TEACHER, ROBOT), "any → oracle (query)"),
    "teacher.policy": (KEYS.teacher_policy(TEACHER, ROBOT), "oracle → asker (reply)"),
    "teacher.distractor": (KEYS.teacher(TEACHER, "distractor"), "teacher console publishes"),
    "robot.features": (KEYS.features(ROBOT), "learner publishes (once, at the start)"),
    "robot.values": (KEYS.values(ROBOT), "learner publishes (every few steps)"),
    "robot.clock": (
        KEYS.robot_clock(ROBOT),
        "learner publishes (a teacher of limited time: every few steps)",
    ),
    "teacher.fleet": (KEYS.fleet_progress(TEACHER), "oracle publishes (a teacher of limited time)"),
    "teacher.fleet.request": (KEYS.fleet_log(TEACHER), "launcher → oracle (query, at the end)"),
    "teacher.fleet.log": (KEYS.fleet_log(TEACHER), "oracle → launcher (reply)"),
    "trainer.predictions": (KEYS.predictions("TRAINER", ROBOT), "trainer publishes"),
    "trainer.report": (KEYS.model_report("TRAINER", ROBOT), "trainer publishes"),
    "collector.receipt.request": (
        KEYS.receipt("COLLECTOR", ROBOT),
        "learner → launcher or recorder (query, when done)",
    ),
    "collector.receipt": (KEYS.receipt("COLLECTOR", ROBOT), "launcher or recorder → learner"),
    "robot.labels.taken": (KEYS.taken_labels(ROBOT), "learner publishes (after a receipt)"),
    "error": ("the key of the query", "any service → asker (reply)"),
    "error.rejected": (KEYS.errors("SERVICE"), "any service publishes"),
}


OUTSIDE_TEACHER = """## An outside teacher

A study's teacher can be any program that speaks this protocol (`[teacher] kind = "external"`
in the study file); `examples/outside_teacher.py` is one, in Python with only `zenoh` and the
standard library. What it must do, and what it may:

**Joining.** `amps run STUDY.toml --listen tcp/127.0.0.1:7450` starts every service but the
teacher and writes `teacher-zenoh.json5` into the run folder: a Zenoh client configuration that
connects to that endpoint (multicast and gossip scouting off, listening nowhere), which
`zenoh.Config.from_file` reads. (Across hosts, `amps run --host HOST` on the host the study
places the teacher on copies the teacher's own configuration from the study's security bundle
there instead: TLS, and the user `teacher.NAME` with its password.) Open the session with it;
never with Zenoh's default configuration.

**Liveliness: who waits for whom.** Every running service holds a liveliness token
`amps/STUDY/alive/ROLE/NAME`: `sim/sim`, `recorder/recorder`, `trainer/NAME`, `learner/ROBOT`,
`launcher/launcher`, and the teacher's `teacher/NAME`, NAME being the study's `[teacher] name`.

1. The launcher starts the sim (unless it is outside too, below), the recorder and the
   trainer, and waits for their tokens.
2. It then waits, for as long as it takes, for `teacher/NAME`. A teacher declares its
   subscriptions (and queryables) first and its token last: the robots start once the token is
   seen, and their first queries follow at once. (Across hosts, each robot waits up to 120 s for
   the tokens of the services the study places on hosts, and for the outside teacher's as long
   as it takes.)
3. The robots run. A teacher that goes away mid-study stops no one: each query then waits the
   robot's `label_timeout_s` (5 s by default) and goes unanswered, each attention request its
   `wait_s`; the launcher says when the teacher's token goes ("left the study") and when it
   is back. A teacher that joins again under the same name carries on.
4. The study is over when the launcher's token `launcher/launcher` goes.

**Feedback queries** (every condition that uses a teacher). A robot publishes a
`feedback.query` and waits up to `label_timeout_s` for the answer; the teacher publishes one
`feedback.label` (keys without their `amps/STUDY/`):

```
robot ROBOT                                    teacher NAME
  feedback.query              ───────────▶
    on robot/ROBOT/query
                              ◀───────────   feedback.label, the query's query_id
                                               on teacher/NAME/label/ROBOT
```

The label carries the query's `query_id`, `robot`, `state` and `action`, `teacher` = NAME (a
robot refuses a label from another teacher than the study's, on another teacher's key, or of a
state or action it does not have), a fresh `label_id`, and `label` +1, -1, or null for no
answer. A robot takes one answer per query: a second label for the same query is refused and
counted nowhere; a query asked again (the same `query_id`) gets the same label again, with the
same `label_id`, which does no harm. A label that comes after the robot stopped waiting is still
taken (as of the robot's next step), unless the robot is done. A query with `recalled: true` is
about a step the robot took earlier. A robot acts in wall-clock time with such a teacher: it
does not wait longer than `label_timeout_s`, and its run does not repeat exactly.

**Attention requests** (`active_amps`, `random_requests`). The robot asks for attention; once
granted it asks up to `n_states` queries, each naming the request, and releases it:

```
robot ROBOT                                    teacher NAME
  attention.request           ───────────▶
    on robot/ROBOT/attention/request
                              ◀───────────   attention.grant, the request's request_id
                                               on teacher/NAME/grant/ROBOT
                                             (or attention.release, reason "away", by NAME,
                                               on robot/ROBOT/attention/release)
  feedback.query, request_id  ───────────▶
                              ◀───────────   feedback.label
  ... up to n_states queries ...
  attention.release           ───────────▶
    reason "done", by ROBOT, on robot/ROBOT/attention/release
```

A request neither granted nor refused within its `wait_s` ends with the robot's own
`attention.release` (reason "expired"); it asks again later. A teacher serving several robots
may grant one request at a time and keep the rest waiting.

**What a teacher must answer, and what it may.**

- `feedback.query` (robots): must answer, with one `feedback.label` each.
- `attention.request` (Active AMPS robots): must grant (`attention.grant`) or refuse
  (`attention.release`, reason "away").
- `teacher.status` (the teacher's own): optional. Robots take the teacher as present until a
  status says `present: false`; while it does, the robots that ask about every action
  (`policy_shaping`, `amps`, `active_amps_no_requests`) ask nothing.
- `feedback.labels.request` (a restarted robot; queryable `teacher/NAME/labels/ROBOT`):
  optional. Unanswered, the labels given while the robot was down are lost to it.
- `teacher.policy.request` (the trainer, the recorder; queryable `teacher/NAME/policy/ROBOT`):
  optional; the oracle answers it. Without it the normalised returns, the AUC, the agreement
  and the feedback model's accuracy are left blank, as with a person.
- `teacher.distractor`: the console's (a person's other work); not for a program.

Every message a teacher sends must arrive (congestion control BLOCK), as one UTF-8 JSON object
with its `type`, `protocol` ("major.minor") and `sent_at`. Across hosts the router's access
rules let the user `teacher.NAME` publish under `amps/STUDY/teacher/NAME/` and on any robot's
`attention/release`, answer queries under `amps/STUDY/teacher/NAME/`, and ask the sim for
`model` and `render` (docs/deploy.md).

"""
"""What a teacher that is an outside program must do: the reference's hand-written part on
teachers."""


OUTSIDE_ENV = """## An outside environment

A study's environments can be served by any program that speaks this protocol (`[sim] kind =
"external"` in the study file): the shape of a bridge to a real robot. `examples/outside_env.py`
is one, in Python with only `zenoh` and the standard library; it serves FrozenLake-v1 4x4
without slipping, the same states, rewards, features and model as the built-in simulator.

**Joining.** `amps run STUDY.toml --listen tcp/127.0.0.1:7450` starts every service but the
simulator and writes `sim-zenoh.json5` into the run folder: a Zenoh client configuration that
connects to that endpoint (multicast and gossip scouting off, listening nowhere). Open the
session with it; never with Zenoh's default configuration. (`--engine inprocess`, which has no
bus, refuses such a study.) The launcher does not check the study's `[env]` against the
built-in tasks: the outside program answers what it serves.

**Across hosts.** Place `"sim"` on the host the program runs on (or reaches the router from) in
the study's `[hosts]`. `amps run STUDY.toml --host HOST` there starts no simulator; it copies the
environment's own configuration from that host's security folder (`zenoh/sim.sim.json5`: a
client of the study's router over TLS with the host's certificate, the user `sim.sim` and its
password; plain TCP with `--insecure`) into its run folder as `sim-zenoh.json5`, owner-only, made
to wait for the router, and prints it and how to join. The router's access rules let the user
`sim.sim`, from that host's certificate only, declare queryables and reply under
`amps/STUDY/sim/`, hold the token `alive/sim/sim`, and watch the other tokens (docs/deploy.md).

**Liveliness.** Declare the queryables below first and the liveliness token
`amps/STUDY/alive/sim/sim` last. On one machine the launcher waits for it, for as long as it
takes (after the recorder, the trainer and the oracle are up, before the teacher when the
teacher is outside too), and starts the robots once it is seen; across hosts each robot waits
for it itself, for as long as it takes (`--wait-for-join sim/sim`; its log says every 30 s what
it waits for). The launcher that collects the results says when the environment joins, when its
token goes ("left the study") and when it is back. The study is over when the launcher's token
`launcher/launcher` goes.

**Stopping and joining again.** An environment may stop mid-study (a bridge restarted, a robot
rebooted) and a new one join under the same token. The new one holds no robot's environment:
it answers their requests "unknown_robot" until each asks `describe` again, which each does (a
robot whose request went unanswered, or was answered "unknown_robot" or "not_started", asks
`describe` again every 0.2 s, however long it takes: the launcher tells the robots of a study
with an outside environment to wait for it, `--wait-for-join sim/sim`, on one machine and
across hosts, and says every 30 s in each robot's log that it still waits). The episode a
robot was in ends there, truncated, with its summary; the robot goes on with its next episode,
and no episode is lost (tests/test_external_env.py stops an environment with kill -9
mid-study, on one machine and across hosts). A robot of the built-in simulator (not told to
wait for an outside one) gives up after 120 s and stops with an error.

**What it must answer.** Queryables on `amps/STUDY/sim/*/OP` (the robot is the key's
second-to-last segment, and the request's `robot` must be it); each query gets one reply, on the
query's key, a UTF-8 JSON object: the message below or an `error` whose `code` says why.

- `describe` (`env.describe.request` → `env.description`): must. Makes (or looks up) the
  robot's environment for its `env_id` and `env_kwargs`; a robot asks again now and then, and
  asking again changes nothing. An environment it does not serve: `error`, code "bad_request".
- `reset` (`env.reset.request` → `env.reset.reply`): must. Starts an episode; `seed`, when
  given, reseeds the environment.
- `step` (`env.step.request` → `env.step.reply`): must. One action of the current episode:
  the next state, the reward, `terminated` (a terminal state), `truncated` (the step limit of
  the description's `max_episode_steps` reached), `hazard`. An action out of range: code
  "invalid_action"; a step before a reset, or after the episode ended: code "not_started".
- `model` (`env.model.request` → `env.model`): must when the teacher is the oracle (it plans
  its teacher policy on the true model, and the normalised returns come from that policy);
  optional otherwise.
- `render` (`env.render.request` → `env.render`): optional; the teacher console draws the
  robot's environment with it.

A request for a robot whose environment it does not hold (before `describe`, or after the
program restarted): code "unknown_robot". With "unknown_robot" or "not_started" (or no answer)
a robot takes its environment as lost: it asks `describe` again (however long, for an outside
environment; up to 120 s for the built-in simulator) and ends the episode it was in. Every
other error stops the robot.

**Per robot.** Each robot has its own environment and its own episodes; requests of different
robots may come at once, those of one robot come one at a time and wait for their reply (5 s at
most for reset and step):

```
robot ROBOT                                    outside environment
  env.describe.request        ───────────▶   (on sim/ROBOT/describe)
                              ◀───────────   env.description
  per episode:
  env.reset.request           ───────────▶   (on sim/ROBOT/reset)
                              ◀───────────   env.reset.reply: the first state
  per action, until terminated or truncated:
  env.step.request            ───────────▶   (on sim/ROBOT/step)
                              ◀───────────   env.step.reply
```

With the oracle as teacher the study's robots wait for every label, so a deterministic outside
environment gives the same episodes as the built-in simulator serving the same task with the
same seed (tests/test_external_env.py).

"""
"""What a program that serves a study's environments must do: the reference's hand-written
part on environments."""


def _type_name(schema: dict[str, Any], defs: dict[str, Any]) -> str:
    if "$ref" in schema:
        return schema["$ref"].rsplit("/", 1)[-1]
    if "anyOf" in schema:
        return " | ".join(_type_name(s, defs) for s in schema["anyOf"])
    if "const" in schema:
        return json.dumps(schema["const"])
    if "enum" in schema:
        return " | ".join(json.dumps(v) for v in schema["enum"])
    kind = schema.get("type", "any")
    if kind == "array":
        return f"array of {_type_name(schema.get('items', {}), defs)}"
    if kind == "object":
        return "object"
    bounds = []
    for word, sign in (("minimum", "≥"), ("exclusiveMinimum", ">"), ("maximum", "≤")):
        if word in schema:
            bounds.append(f"{sign} {schema[word]}")
    if "pattern" in schema:
        bounds.append("id")
    return kind + (f" ({', '.join(bounds)})" if bounds else "")


def docstring_text(doc: str | None, width: int = 100) -> str:
    """A docstring as Markdown for the reference: every paragraph whole (not only its first
    line), filled to `width`."""
    paragraphs = inspect.cleandoc(doc or "").split("\n\n")
    return "\n\n".join(textwrap.fill(" ".join(p.split()), width) for p in paragraphs if p.strip())


def message_section(cls: type[Message]) -> str:
    schema = cls.model_json_schema(by_alias=True)
    defs = schema.get("$defs", {})
    tag = cls.model_fields["type"].default
    key, direction = WHERE.get(tag, ("", ""))
    doc = docstring_text(cls.__doc__)
    lines = [
        f"### `{tag}` — {cls.__name__}",
        "",
        doc,
        "",
        f"- key: `{key}`",
        f"- direction: {direction}",
        f"- delivery: {'must arrive (congestion control BLOCK)' if cls.must_arrive else 'telemetry (may be dropped under load)'}",  # noqa: E501
        "",
        "| field | type | required | meaning |",
        "|---|---|---|---|",
    ]
    required = set(schema.get("required", []))
    for name, prop in schema["properties"].items():
        desc = (prop.get("description") or "").replace("\n", " ").replace("|", "\\|")
        kind = _type_name(prop, defs).replace("|", "\\|")
        needed = "yes" if name in required else "no"
        lines.append(f"| `{name}` | {kind} | {needed} | {desc} |")
    return "\n".join(lines) + "\n"


def protocol_markdown() -> str:
    """The whole reference as Markdown."""
    head = f"""# Active AMPS wire protocol, version {PROTOCOL_VERSION}

Generated by `amps protocol` from the models in `schemas/messages.py` (the prose from
`schemas/reference.py`); a test keeps this file in sync with them. Do not edit it by hand.

The same messages as one machine-readable JSON Schema (draft 2020-12) are in
`docs/protocol.schema.json`, printed by `amps protocol --json-schema` and kept in sync the same
way. Validate payloads against it, or generate types from it, in any language. A payload is valid
when it matches exactly one of its `oneOf` entries; each entry requires the `type` tag, which the
tables below list as not required because a receiver that expects one message on a key fills it
in. Send it always.

## Encoding

Every payload is one UTF-8 JSON object. Every message has the fields `protocol` (the sender's
version, "major.minor"), `sent_at` (seconds since the Unix epoch) and `type` (the tag below).
Peers with the same major version understand each other: a minor version only adds optional
fields, and unknown fields are ignored. A payload that does not decode is dropped and reported
on `amps/STUDY/errors/SERVICE`; a query that does not decode is answered with an `error` reply.

## Keys

Every key starts with `amps/STUDY/`. The role that publishes or answers comes next, so access
control can be written per role:

| key | who |
|---|---|
| `amps/STUDY/sim/ROBOT/{{describe,reset,step,render,model}}` | the simulator answers (queries) |
| `amps/STUDY/robot/ROBOT/...` | the robot's learner publishes |
| `amps/STUDY/teacher/TEACHER/...` | a teacher publishes (labels and grants end in `/ROBOT`) |
| `amps/STUDY/trainer/TRAINER/...` | the feedback-model trainer publishes (per robot) |
| `amps/STUDY/alive/ROLE/NAME` | liveliness token of every running service |
| `amps/STUDY/errors/SERVICE` | rejected payloads |

**Names and ids.** Every name that becomes a key segment — the study id, robot ids, the
teacher's, trainer's and every service's name — is 1 to 64 letters, digits, `_`, `-` or `.`,
starting with a letter or digit (`[A-Za-z0-9][A-Za-z0-9_.-]*`; no `/`, `*`, `$`, `#` or `?`);
a message whose `robot` or `teacher` field does not name the key it came on is refused. Message ids
(`query_id`, `label_id`, `request_id`, `summary_id`, `answer_id`) are opaque strings the sender
chooses, unique within the study: receivers compare them and never parse them (the project's
services use 32 hex digits of 128 random bits; any unique string will do). A reply names the id of
what it answers: a label its query's `query_id`, a grant and a release the request's `request_id`.

## A robot's conversation

1. `env.describe.request` to the sim: it creates the robot's environment and replies with an
   `env.description` (sizes, action names, state features).
2. For each episode: `env.reset.request`, then `env.step.request` per action, each answered.
3. After each action the learner publishes a `robot.step`; after each episode a `robot.episode`.
4. When it wants the teacher's judgement it publishes a `feedback.query`; the teacher answers
   with a `feedback.label` naming the query. Each label has its own id, and a learner counts a
   label id once, however often it arrives.

{OUTSIDE_TEACHER}{OUTSIDE_ENV}## Messages

"""
    return head + "\n".join(message_section(cls) for cls in ALL_MESSAGES)


SCHEMA_ID = f"urn:active-amps:protocol:{PROTOCOL_VERSION}"
"""The schema's `$id`: names the protocol version, since the schema changes with it."""


def protocol_json_schema() -> dict[str, Any]:
    """One JSON Schema (draft 2020-12) for every message: pydantic's schema of the codec's own
    union (what `decode_any` accepts), a `oneOf` over the messages in `$defs` told apart by the
    `type` tag."""
    union = ANY_MESSAGE.json_schema(by_alias=True, mode="validation")
    # A model alone takes a payload without its tag (the tag's default fills it in, as in a label
    # inside `feedback.labels`); the union does not, having nothing else to tell the messages
    # apart by. JSON Schema validators ignore the OpenAPI `discriminator`, so each of the union's
    # entries requires the tag in so many words.
    union["oneOf"] = [{**entry, "required": ["type"]} for entry in union["oneOf"]]
    return {
        "$schema": GenerateJsonSchema.schema_dialect,
        "$id": SCHEMA_ID,
        "title": f"Active AMPS wire protocol, version {PROTOCOL_VERSION}",
        "description": (
            f"Every message of the Active AMPS wire protocol, version {PROTOCOL_VERSION}: each "
            "payload is one UTF-8 JSON object, and its `type` tag says which message it is. "
            "Unknown fields are ignored (a minor version only adds optional fields). Which key "
            "each message travels on, and who sends it, is in docs/protocol.md. Generated by "
            "`amps protocol --json-schema` from schemas/messages.py."
        ),
        "oneOf": union["oneOf"],
        "discriminator": union["discriminator"],
        "$defs": union["$defs"],
    }


def protocol_json_schema_text() -> str:
    """The schema as the text of `docs/protocol.schema.json`."""
    return json.dumps(protocol_json_schema(), indent=2, ensure_ascii=False) + "\n"
