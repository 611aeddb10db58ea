"""An outside teacher for an Active AMPS study, written from docs/protocol.md alone.

It imports only `zenoh` and Python's standard library: no project code. A study whose teacher is
an outside program (`[teacher] kind = "external"`) is started with `amps run`, which writes the
teacher's Zenoh configuration into its run folder and waits for the teacher to join:

    .venv/bin/amps run STUDY.toml --listen tcp/127.0.0.1:7450
    python examples/outside_teacher.py --config runs/ID/TIME/teacher-zenoh.json5 \\
        --study ID --name NAME --rule approve --log labels.jsonl

What it does, as docs/protocol.md ("An outside teacher") asks:

1. opens a Zenoh session with the configuration given (multicast scouting forced off);
2. subscribes to the robots' feedback queries and attention requests, and answers the
   "labels given since" question of a restarted robot;
3. only then declares its liveliness token, `amps/STUDY/alive/teacher/NAME`: the study starts its
   robots once it sees it;
4. grants every attention request (`attention.grant`), and answers every feedback query with a
   `feedback.label` by its rule (always approve, always disapprove, or a table of the actions it
   approves per state); a query asked again gets the same label, with the same id;
5. publishes a `teacher.status` (present) every few seconds (optional in the protocol);
6. writes each label it sends, once, as one JSON object a line to `--log`;
7. ends when the study ends (the launcher's liveliness token goes), or on Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import re
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import zenoh

PROTOCOL = "1.5"
"""The protocol version this teacher was written from (docs/protocol.md): a receiver takes any
1.x message."""
STATUS_EVERY_S = 2.0
"""How often the teacher says it is present."""
ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
"""Study, robot and teacher ids (docs/protocol.md, Keys)."""
RULES = ("approve", "disapprove", "table")


def message(kind: str, **fields: Any) -> dict[str, Any]:
    """A message of the protocol: its fields with the three every message has."""
    return {"protocol": PROTOCOL, "sent_at": time.time(), "type": kind, **fields}


def encode(payload: dict[str, Any]) -> bytes:
    return json.dumps(payload, separators=(",", ":")).encode("utf-8")


def decode(data: bytes, kind: str) -> dict[str, Any] | None:
    """The payload as a dict if it is a `kind` message of protocol 1.x, else None."""
    try:
        payload = json.loads(data)
    except (UnicodeDecodeError, ValueError):
        return None
    if not isinstance(payload, dict) or payload.get("type", kind) != kind:
        return None
    if not str(payload.get("protocol", PROTOCOL)).startswith("1."):
        return None
    return payload


class Rule:
    """The teacher's judgement of (state, action): +1, -1, or None (it chooses not to answer)."""

    def __init__(self, name: str, table: dict[int, set[int]], otherwise: str) -> None:
        self.name, self.table, self.otherwise = name, table, otherwise

    def __call__(self, state: int, action: int) -> int | None:
        if self.name == "approve":
            return 1
        if self.name == "disapprove":
            return -1
        if state in self.table:
            return 1 if action in self.table[state] else -1
        return {"approve": 1, "disapprove": -1, "skip": None}[self.otherwise]


def load_table(path: Path) -> dict[int, set[int]]:
    """A JSON object: state (as a string) → the actions approved there."""
    raw = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(raw, dict):
        raise ValueError("the table is a JSON object of state -> list of approved actions")
    return {int(state): {int(a) for a in actions} for state, actions in raw.items()}


class Teacher:
    """One outside teacher in one study."""

    def __init__(self, session: zenoh.Session, study: str, name: str, rule: Rule, log: Any):
        self.session, self.study, self.name, self.rule, self.log = session, study, name, rule, log
        self.root = f"amps/{study}"
        self.inbox: queue.Queue[tuple[str, str, bytes]] = queue.Queue()
        self.answers: dict[str, bytes] = {}
        """Each answered query's label (encoded), by query id: asked again, sent again."""
        self.given: dict[str, list[dict[str, Any]]] = {}
        """The labels given, per robot (for a restarted robot's `feedback.labels.request`)."""
        self.lock = threading.Lock()
        self.over = threading.Event()
        self.launcher_seen = False
        self.sent = self.again = self.granted = 0
        self.keep: list[Any] = []

    # -- publishing ----------------------------------------------------------------------------
    def put(self, key: str, payload: bytes) -> None:
        # Every message a teacher sends must arrive: congestion control BLOCK (docs/protocol.md).
        self.session.put(
            key,
            payload,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    # -- joining -------------------------------------------------------------------------------
    def join(self) -> None:
        """Listen first, then declare the liveliness token the study waits for."""
        liveliness = self.session.liveliness()
        for topic in ("query", "attention/request"):
            self.keep.append(
                self.session.declare_subscriber(f"{self.root}/robot/*/{topic}", self.arrived)
            )
        self.keep.append(
            self.session.declare_queryable(
                f"{self.root}/teacher/{self.name}/labels/*", self.labels_since
            )
        )
        self.keep.append(
            liveliness.declare_subscriber(
                f"{self.root}/alive/launcher/launcher", self.launcher, history=True
            )
        )
        self.keep.append(liveliness.declare_token(f"{self.root}/alive/teacher/{self.name}"))
        print(f"teacher {self.name} joined study {self.study}", file=sys.stderr, flush=True)

    def arrived(self, sample: zenoh.Sample) -> None:
        # (on a Zenoh thread: hand it to the main loop)
        if sample.kind == zenoh.SampleKind.PUT:
            key = str(sample.key_expr)
            self.inbox.put((key.rsplit("/", 1)[-1], key, sample.payload.to_bytes()))

    def launcher(self, sample: zenoh.Sample) -> None:
        """The study's launcher comes (PUT) and, when the study is over, goes (DELETE)."""
        if sample.kind == zenoh.SampleKind.PUT:
            self.launcher_seen = True
        elif self.launcher_seen:
            self.over.set()

    # -- answering -----------------------------------------------------------------------------
    def handle(self, topic: str, key: str, data: bytes) -> None:
        robot = key.split("/")[-2] if topic == "query" else key.split("/")[-3]
        if topic == "query":
            query = decode(data, "feedback.query")
            if query is not None and query.get("robot") == robot and ID.match(robot):
                self.answer(query)
        else:
            request = decode(data, "attention.request")
            if request is not None and request.get("robot") == robot and ID.match(robot):
                self.grant(request)

    def answer(self, query: dict[str, Any]) -> None:
        robot, query_id = query["robot"], query.get("query_id")
        key = f"{self.root}/teacher/{self.name}/label/{robot}"
        if query_id is not None and query_id in self.answers:
            self.put(key, self.answers[query_id])  # asked again: the same label, the same id
            self.again += 1
            return
        state, action = int(query["state"]), int(query["action"])
        label = message(
            "feedback.label",
            label_id=uuid.uuid4().hex,
            query_id=query_id,
            robot=robot,
            teacher=self.name,
            state=state,
            action=action,
            label=self.rule(state, action),
            delay_actions=0,
            attending=True,
        )
        payload = encode(label)
        with self.lock:
            if query_id is not None:
                self.answers[query_id] = payload
            self.given.setdefault(robot, []).append(label)
        self.put(key, payload)
        self.sent += 1
        if self.log is not None:
            self.log.write(json.dumps(label) + "\n")
            self.log.flush()

    def grant(self, request: dict[str, Any]) -> None:
        robot = request["robot"]
        grant = message(
            "attention.grant", request_id=request["request_id"], robot=robot, teacher=self.name
        )
        self.put(f"{self.root}/teacher/{self.name}/grant/{robot}", encode(grant))
        self.granted += 1

    def labels_since(self, query: zenoh.Query) -> None:
        """A restarted robot asks for the labels given it since a time (optional to answer)."""
        with query:
            data = query.payload.to_bytes() if query.payload is not None else b""
            request = decode(data, "feedback.labels.request")
            if request is None:
                error = message("error", code="bad_request", message="not a labels request")
                query.reply(query.key_expr, encode(error))
                return
            robot, since = request.get("robot", ""), float(request.get("since", 0.0))
            with self.lock:
                labels = [lab for lab in self.given.get(robot, []) if lab["sent_at"] >= since]
            reply = message("feedback.labels", robot=robot, teacher=self.name, labels=labels)
            query.reply(query.key_expr, encode(reply))

    def status(self) -> None:
        status = message(
            "teacher.status",
            teacher=self.name,
            present=True,
            serving=None,
            queue_length=self.inbox.qsize(),
        )
        self.put(f"{self.root}/teacher/{self.name}/status", encode(status))

    def serve(self, stop: threading.Event) -> None:
        """Answer what arrives until the study is over or `stop` is set."""
        next_status = 0.0
        while not (stop.is_set() or self.over.is_set()):
            now = time.monotonic()
            if now >= next_status:
                self.status()
                next_status = now + STATUS_EVERY_S
            try:
                topic, key, data = self.inbox.get(timeout=min(0.2, next_status - now))
            except queue.Empty:
                continue
            self.handle(topic, key, data)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python examples/outside_teacher.py",
        description="An outside teacher of an Active AMPS study (only zenoh and the standard "
        "library): grants every attention request and labels every query by a simple rule.",
    )
    parser.add_argument(
        "--config",
        type=Path,
        required=True,
        help="the Zenoh configuration `amps run` wrote (RUN/teacher-zenoh.json5)",
    )
    parser.add_argument("--study", required=True, help="the study's id")
    parser.add_argument("--name", required=True, help="the teacher's name ([teacher] name)")
    parser.add_argument(
        "--rule",
        choices=RULES,
        default="approve",
        help="approve (+1) or disapprove (-1) every action, or table: by --table (default: "
        "approve)",
    )
    parser.add_argument(
        "--table",
        type=Path,
        help='with --rule table: a JSON object of state -> approved actions, e.g. {"0": [1, 2]}; '
        "the other actions of a listed state are disapproved",
    )
    parser.add_argument(
        "--otherwise",
        choices=("approve", "disapprove", "skip"),
        default="approve",
        help="with --rule table: the label in a state the table does not list (skip: answer "
        "with no label)",
    )
    parser.add_argument("--log", type=Path, help="write every label sent here, one JSON a line")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for what, value in (("study", args.study), ("name", args.name)):
        if not ID.match(value):
            print(f"error: --{what} {value!r} is not an id (docs/protocol.md)", file=sys.stderr)
            return 2
    table: dict[int, set[int]] = {}
    if args.rule == "table":
        if args.table is None:
            print("error: --rule table needs --table FILE", file=sys.stderr)
            return 2
        try:
            table = load_table(args.table)
        except (OSError, ValueError, TypeError) as exc:
            print(f"error: cannot read the table {args.table}: {exc}", file=sys.stderr)
            return 2
    try:
        conf = zenoh.Config.from_file(str(args.config))
    except (OSError, zenoh.ZError) as exc:
        print(f"error: cannot read the Zenoh configuration {args.config}: {exc}", file=sys.stderr)
        return 2
    conf.insert_json5("scouting/multicast/enabled", "false")  # never, whatever the file says
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    log = args.log.open("a", encoding="utf-8") if args.log else None
    try:
        with zenoh.open(conf) as session:
            teacher = Teacher(
                session, args.study, args.name, Rule(args.rule, table, args.otherwise), log
            )
            teacher.join()
            with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C: stop, and say what was done
                teacher.serve(stop)
            why = "the study is over" if teacher.over.is_set() else "stopped"
            print(
                f"teacher {args.name}: {why}; {teacher.sent} labels sent ({teacher.again} "
                f"sent again), {teacher.granted} attention requests granted",
                file=sys.stderr,
                flush=True,
            )
    except zenoh.ZError as exc:
        print(f"error: Zenoh: {exc}", file=sys.stderr)
        return 1
    finally:
        if log is not None:
            log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
