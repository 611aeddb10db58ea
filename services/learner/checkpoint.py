"""A robot's checkpoint: what it needs to resume after a crash, and a journal of its labels.

The checkpoint is written at the end of every episode, atomically (a temporary file renamed over
the old one). Between checkpoints each teacher label is appended to a journal *before* it is
applied, so a robot killed mid-episode loses that episode's steps (they are redone, and their
summary was never published: no double count) but no label: on resume the journal's labels that
the checkpoint does not hold yet are applied again, each exactly once (by label id).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used (another robot spec, or unreadable)."""


@dataclass
class Checkpoint:
    """Everything a robot resumes from."""

    spec: str
    episodes_done: int
    clock: int
    q: NDArray[np.float64]
    delta: NDArray[np.float64]
    judged: NDArray[np.int64]
    transitions: list[tuple[int, int, int, int]]
    known: list[int]
    t: int
    since_request: int
    snapshots: int
    labels_seen: list[str]
    pending_labels: list[dict[str, Any]]
    agent_rng: dict[str, Any]
    robot_rng: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class JournalEntry:
    label_id: str
    state: int
    action: int
    label: int


class CheckpointStore:
    """One robot's checkpoint file and label journal in a folder."""

    def __init__(self, folder: Path, robot: str) -> None:
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = folder / f"{robot}.npz"
        self.journal_path = folder / f"{robot}.labels.jsonl"
        self._journal = self.journal_path.open("a", encoding="utf-8")

    def close(self) -> None:
        self._journal.close()

    def save(self, ckpt: Checkpoint) -> None:
        meta = {
            "spec": ckpt.spec,
            "episodes_done": ckpt.episodes_done,
            "clock": ckpt.clock,
            "transitions": ckpt.transitions,
            "known": ckpt.known,
            "t": ckpt.t,
            "since_request": ckpt.since_request,
            "snapshots": ckpt.snapshots,
            "labels_seen": ckpt.labels_seen,
            "pending_labels": ckpt.pending_labels,
            "agent_rng": ckpt.agent_rng,
            "robot_rng": ckpt.robot_rng,
            "extra": ckpt.extra,
        }
        tmp = self.path.with_suffix(".tmp.npz")
        with tmp.open("wb") as f:
            np.savez(
                f,
                q=ckpt.q,
                delta=ckpt.delta,
                judged=ckpt.judged,
                meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        # The labels journaled so far are in the checkpoint now.
        self._journal.close()
        self._journal = self.journal_path.open("w", encoding="utf-8")

    def load(self, spec: str) -> Checkpoint | None:
        """The last checkpoint, or None; CheckpointError if it was made for another spec."""
        if not self.path.exists():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as data:
                raw = data["meta"]
                # UTF-8 bytes; checkpoints of earlier versions hold a numpy string
                meta = json.loads(raw.tobytes() if raw.dtype == np.uint8 else str(raw))
                q, delta, judged = data["q"], data["delta"], data["judged"]
        except (OSError, ValueError, KeyError) as exc:
            raise CheckpointError(f"checkpoint {self.path} is unreadable: {exc}") from None
        if meta["spec"] != spec:
            raise CheckpointError(
                f"checkpoint {self.path} was made for another robot spec: remove it to start "
                "afresh, or give another checkpoint folder"
            )
        return Checkpoint(
            spec=meta["spec"],
            episodes_done=meta["episodes_done"],
            clock=meta["clock"],
            q=q,
            delta=delta,
            judged=judged,
            transitions=[tuple(t) for t in meta["transitions"]],
            known=meta["known"],
            t=meta["t"],
            since_request=meta["since_request"],
            snapshots=meta["snapshots"],
            labels_seen=meta["labels_seen"],
            pending_labels=meta["pending_labels"],
            agent_rng=meta["agent_rng"],
            robot_rng=meta["robot_rng"],
            extra=meta.get("extra", {}),
        )

    def journal(self, label_id: str, state: int, action: int, label: int) -> None:
        """Append a label before it is applied (flushed to the OS: survives kill -9)."""
        entry = {"label_id": label_id, "state": state, "action": action, "label": label}
        self._journal.write(json.dumps(entry) + "\n")
        self._journal.flush()

    def journal_entries(self) -> list[JournalEntry]:
        """Labels journaled since the last checkpoint (a torn last line is skipped)."""
        if not self.journal_path.exists():
            return []
        entries = []
        for line in self.journal_path.read_text(encoding="utf-8").splitlines():
            try:
                raw = json.loads(line)
                entries.append(
                    JournalEntry(raw["label_id"], raw["state"], raw["action"], raw["label"])
                )
            except (ValueError, KeyError, TypeError):
                continue
        return entries
