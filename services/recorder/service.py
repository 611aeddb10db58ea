"""The recorder service: every message of a study, appended to the study store.

Zenoh callbacks only enqueue (key, payload, time). One writer thread decodes, batches and
commits: a transaction every `flush_s` seconds or every `batch` rows, whichever comes first, so
a `kill -9` loses at most what arrived since the last commit. Payloads that do not decode are
rejected (counted and reported on the errors key) and not stored. Liveliness tokens of the
study's services are stored too (``alive.join`` / ``alive.leave`` rows).

When a robot reports that it is done, the recorder asks the study's oracle for its teacher
policy for that robot and stores the reply, so reports can normalise returns from the store.

Receipts: what the recorder keeps to answer them stays bounded however long the study. Which of
a robot's answers are stored it asks of the store itself (a read-only connection: committed rows
only, of this session and of earlier ones); its episode numbers it keeps as ranges (a robot's
summaries come in order: a few ranges for thousands of episodes); and of the ids a robot's
requests repeat (refusals, answers taken, queries unanswered) only those of its last request, to
write each once (a robot repeats an id only in consecutive requests, until every collector
confirmed it).
"""

from __future__ import annotations

import bisect
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from schemas import DecodeError, decode_any, encode
from schemas.keys import misplaced, segment
from schemas.messages import (
    EpisodeSummary,
    Receipt,
    ReceiptRequest,
    RobotStatus,
    TakenLabels,
    TeacherPolicy,
    TeacherPolicyRequest,
)
from services.bus import Bus, RemoteError, RequestTimeout
from services.recorder.store import (
    Record,
    Store,
    alive_record,
    record_of,
    refused_labels_record,
    taken_labels_record,
    unanswered_queries_record,
)

log = logging.getLogger(__name__)

FLUSH_S = 0.02
"""Longest time a received message waits before it is committed."""
BATCH = 2000
"""Most rows in one transaction."""
QUEUE_MAX = 200_000
"""Messages held in memory before the Zenoh callback blocks (backpressure on the publishers)."""
DRAIN_S = 0.5
"""On stop: how long to keep listening for messages still in flight."""
POLICY_TIMEOUT_S = 5.0
STATS_PERIOD_S = 10.0


@dataclass
class RecorderConfig:
    """How the recorder stores a study."""

    store: Path
    """The store file (``store.sqlite`` in the run folder); appended to if it exists."""
    flush_s: float = FLUSH_S
    """Longest time between a message's arrival and its commit."""
    batch: int = BATCH
    """Most rows in one transaction."""
    drain_s: float = DRAIN_S
    """On stop, how long to keep listening for messages in flight."""
    fetch_policies: bool = True
    """Ask the oracle for its teacher policy for each robot that finishes."""


_Item = tuple[str, bytes, float] | Record | threading.Event | None
"""A sample, a ready row, a flush marker, or None: stop."""
_TIMEOUT = object()


@dataclass
class RecorderStats:
    received: int = 0
    stored: int = 0
    duplicates: int = 0
    rejected: int = 0
    commits: int = 0
    max_commit_ms: float = 0.0
    policies: set[str] = field(default_factory=set)


class EpisodeRanges:
    """A set of episode numbers as sorted, disjoint ranges `[start, end)`: a robot's summaries
    come in order, so its thousands of episodes take a range or two (one more per gap)."""

    def __init__(self) -> None:
        self.starts: list[int] = []
        self.ends: list[int] = []

    def add(self, n: int) -> None:
        i = bisect.bisect_right(self.starts, n)  # the ranges before i start at n or before
        if i > 0 and n < self.ends[i - 1]:
            return
        joins_left = i > 0 and self.ends[i - 1] == n
        joins_right = i < len(self.starts) and self.starts[i] == n + 1
        if joins_left and joins_right:
            self.ends[i - 1] = self.ends[i]
            del self.starts[i], self.ends[i]
        elif joins_left:
            self.ends[i - 1] = n + 1
        elif joins_right:
            self.starts[i] = n
        else:
            self.starts.insert(i, n)
            self.ends.insert(i, n + 1)

    def numbers(self) -> list[int]:
        """Every number held, in increasing order."""
        return [n for a, b in zip(self.starts, self.ends, strict=True) for n in range(a, b)]

    def __len__(self) -> int:
        """The number of ranges (not of numbers)."""
        return len(self.starts)


class Recorder:
    """The queue and the writer thread between the bus and the store."""

    def __init__(self, bus: Bus, config: RecorderConfig) -> None:
        self.bus = bus
        self.config = config
        self.store = Store.create_or_append(config.store, study=bus.keys.study)
        self._reader = Store.open_readonly(config.store, check=False)
        """A connection of its own for receipts: it sees only committed rows."""
        self.queue: queue.Queue[_Item] = queue.Queue(maxsize=QUEUE_MAX)
        self.stats = RecorderStats()
        self._writer = threading.Thread(target=self._write_loop, name="recorder-writer")
        self._policy_jobs: queue.Queue[str | None] = queue.Queue()
        self._policy_worker = threading.Thread(
            target=self._policy_loop, name="recorder-policies", daemon=True
        )
        self._batch_episodes: list[tuple[str, int]] = []
        self.episodes_stored: dict[str, EpisodeRanges] = {}
        """Each robot's episode numbers committed (for receipts): this session's commits, and
        those of earlier sessions, read from the store on the robot's first receipt."""
        self._episodes_read: set[str] = set()
        """The robots whose episodes of earlier sessions were read from the store."""
        self._refusals_asked: dict[str, set[str]] = {}
        """The answers each robot's last receipt request named refused (stored)."""
        self._taken_asked: dict[str, set[str]] = {}
        """The answers each robot's last receipt request named taken in (stored)."""
        self._unanswered_asked: dict[str, set[str]] = {}
        """The queries each robot's last receipt request named unanswered (stored)."""
        self._stored_lock = threading.Lock()
        self._reader_lock = threading.Lock()
        self._subscriber: zenoh.Subscriber[None] | None = None
        self._liveliness: zenoh.Subscriber[None] | None = None
        self._receipts: zenoh.Queryable[None] | None = None

    # -- Zenoh callbacks: enqueue only --------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time()))

    def on_alive(self, sample: zenoh.Sample) -> None:
        joined = sample.kind == zenoh.SampleKind.PUT
        self.queue.put(alive_record(str(sample.key_expr), joined, time.time()))

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._writer.start()
        self._policy_worker.start()
        session = self.bus.session
        self._subscriber = session.declare_subscriber(self.bus.keys.everything, self.on_sample)
        self._liveliness = session.liveliness().declare_subscriber(
            self.bus.keys.alive(), self.on_alive, history=True
        )
        self._receipts = self.bus.serve(
            self.bus.keys.receipt(self.bus.name, "*"), ReceiptRequest, self.receipt
        )

    def receipt(self, request: ReceiptRequest, key: str) -> Receipt:
        """Which of the robot's episode summaries are committed to the store (and, stored, the
        answers it refused and those it took, so that the labels view holds what the robot
        applied: not a refused answer, nor another answer to a query than the one it took,
        such as one that never reached it from a teacher killed as it sent it).

        Which answers it holds, the store says (committed rows, of any session); of the ids a
        request names, those its robot's last request named too are not stored again (a robot
        repeats one until every collector confirmed it, then forgets it)."""
        robot = request.robot
        rows: list[Record] = []
        with self._stored_lock:
            if segment(key, -1) == robot:
                for ids, asked, row in (
                    (request.labels_refused, self._refusals_asked, refused_labels_record),
                    (request.labels_taken, self._taken_asked, taken_labels_record),
                    (
                        request.queries_unanswered,
                        self._unanswered_asked,
                        unanswered_queries_record,
                    ),
                ):
                    last = asked.get(robot, set())
                    new = list(dict.fromkeys(i for i in ids if i not in last))
                    asked[robot] = set(ids)
                    if new:
                        rows.append(row(robot, new, key, time.time()))
        for record in rows:  # not under the lock: a full queue waits for the writer, which
            self.queue.put(record)  # takes the lock after each commit
        with self._reader_lock:
            if robot not in self._episodes_read:  # earlier sessions' summaries, once
                earlier = self._reader.episode_numbers(robot)
                with self._stored_lock:
                    ranges = self.episodes_stored.setdefault(robot, EpisodeRanges())
                    for n in earlier:
                        ranges.add(n)
                self._episodes_read.add(robot)
            # committed before it is read: what it confirms is in the store
            held = self._reader.labels_held(robot, request.labels_taken)
        with self._stored_lock:
            stored = self.episodes_stored.get(robot)
            episodes = stored.numbers() if stored is not None else []
        missing = [i for i in request.labels_taken if i not in held]
        return Receipt(
            collector=self.bus.name,
            robot=robot,
            episodes=episodes,
            labels_missing=missing,
        )

    def held_ids(self) -> int:
        """How many ids (and episode ranges) the recorder keeps for receipts: bounded by the
        robots' requests, not by the study's length."""
        with self._stored_lock:
            asked = (self._refusals_asked, self._taken_asked, self._unanswered_asked)
            return sum(len(ids) for noted in asked for ids in noted.values()) + sum(
                len(ranges) for ranges in self.episodes_stored.values()
            )

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until everything received so far is committed; False if `timeout` passed."""
        done = threading.Event()
        self.queue.put(done)
        return done.wait(timeout)

    def stop(self) -> None:
        """Keep listening `drain_s` for messages in flight, then commit the rest and close."""
        time.sleep(self.config.drain_s)
        self._policy_jobs.put(None)
        self._policy_worker.join(timeout=POLICY_TIMEOUT_S + 1)
        for entity in (self._subscriber, self._liveliness, self._receipts):
            if entity is not None:
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    log.debug("undeclare failed", exc_info=True)
        self.queue.put(None)
        self._writer.join()
        with self._reader_lock:  # before the writer's: the last connection to close folds the
            self._reader.close()  # journal (WAL) into the store file, and a reader's cannot
        self.store.close()
        log.info(
            "recorder stopped: %d stored, %d duplicates, %d rejected in this session",
            self.stats.stored,
            self.stats.duplicates,
            self.stats.rejected,
        )

    # -- the writer ---------------------------------------------------------------------------
    def _records(self, item: tuple[str, bytes, float] | Record) -> list[Record]:
        """The rows for one received item: none if refused, one, or (for labels a robot sent
        again) its own row and one per label."""
        if isinstance(item, Record):
            return [item]
        key, payload, received_at = item
        try:
            message = decode_any(payload)
        except DecodeError as exc:
            self.stats.rejected += 1
            self.bus.reject(key, str(exc))
            return []
        reason = misplaced(self.bus.keys, str(getattr(message, "type", "")), key, message)
        if reason is not None:
            self.stats.rejected += 1
            self.bus.reject(key, reason)
            return []
        if (
            self.config.fetch_policies
            and isinstance(message, RobotStatus)
            and message.phase in ("done", "failed")
        ):
            self._policy_jobs.put(message.robot)
        if isinstance(message, EpisodeSummary):
            self._batch_episodes.append((message.robot, message.episode))
        records = [record_of(key, message, payload, received_at)]
        if isinstance(message, TakenLabels) and segment(key, -3) == message.robot:
            # each answer a robot sent again is stored as the label it is, once by its id
            for label in message.labels:
                if label.robot == message.robot:
                    label_key = self.bus.keys.label(label.teacher, label.robot)
                    records.append(record_of(label_key, label, encode(label), received_at))
        return records

    def _write_loop(self) -> None:
        batch: list[Record] = []
        first_at = 0.0
        while True:
            wait = None if not batch else max(0.0, first_at + self.config.flush_s - time.time())
            item: object
            try:
                item = self.queue.get(timeout=wait)
            except queue.Empty:
                item = _TIMEOUT
            if item is None or isinstance(item, threading.Event):
                self._commit(batch)
                batch = []
                if item is None:
                    return
                item.set()
                continue
            if isinstance(item, (tuple, Record)):
                self.stats.received += 1
                records = self._records(item)
                if records:
                    if not batch:
                        first_at = time.time()
                    batch.extend(records)
            if batch and (
                len(batch) >= self.config.batch or time.time() >= first_at + self.config.flush_s
            ):
                self._commit(batch)
                batch = []

    def _commit(self, batch: list[Record]) -> None:
        if not batch:
            return
        started = time.perf_counter()
        episodes, self._batch_episodes = self._batch_episodes, []
        try:
            added = self.store.append(batch)
        except Exception:
            log.exception("could not store %d messages", len(batch))
            return
        with self._stored_lock:
            for robot, episode in episodes:
                self.episodes_stored.setdefault(robot, EpisodeRanges()).add(episode)
        elapsed_ms = (time.perf_counter() - started) * 1e3
        self.stats.stored += added
        self.stats.duplicates += len(batch) - added
        self.stats.commits += 1
        self.stats.max_commit_ms = max(self.stats.max_commit_ms, elapsed_ms)

    # -- teacher policies ---------------------------------------------------------------------
    def _policy_loop(self) -> None:
        while True:
            robot = self._policy_jobs.get()
            if robot is None:
                return
            if robot in self.stats.policies:
                continue
            self.stats.policies.add(robot)
            key = self.bus.keys.teacher_policy("*", robot)
            try:
                policy = self.bus.request(
                    key, TeacherPolicyRequest(robot=robot), TeacherPolicy, POLICY_TIMEOUT_S
                )
            except (RemoteError, RequestTimeout, DecodeError) as exc:
                log.info("no teacher policy for %s: %s", robot, exc)
                continue
            concrete = self.bus.keys.teacher_policy(policy.teacher, robot)
            self.queue.put(record_of(concrete, policy, encode(policy), time.time()))


def run(bus: Bus, config: RecorderConfig, stop: threading.Event | None = None) -> Recorder:
    """Record the study until `stop` is set (or forever), then drain and close the store."""
    recorder = Recorder(bus, config)
    recorder.start()
    log.info("recording study %s into %s", bus.keys.study, config.store)
    stop = stop or threading.Event()
    try:
        last = time.monotonic()
        while not stop.wait(0.2):
            if time.monotonic() - last >= STATS_PERIOD_S:
                last = time.monotonic()
                s = recorder.stats
                log.info(
                    "received %d, stored %d, duplicates %d, rejected %d, queue %d, "
                    "slowest commit %.1f ms",
                    s.received,
                    s.stored,
                    s.duplicates,
                    s.rejected,
                    recorder.queue.qsize(),
                    s.max_commit_ms,
                )
    finally:
        recorder.stop()
    return recorder
