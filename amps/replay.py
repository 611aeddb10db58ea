"""`amps replay STORE_OR_RUN_FOLDER`: re-publish a recorded study on the bus.

Messages go out in the order the recorder received them, each on its key, with the original
spacing divided by ``--speed`` (``--speed 0``: as fast as possible); a gap longer than
``--max-gap`` seconds (after scaling) is shortened to it. ``--study NEW`` rewrites the keys'
study segment, so a replay does not mix with a live study of the same id. Liveliness rows are
not replayed (they are not messages); payloads this version cannot decode are skipped and
counted. Ctrl-C stops cleanly.

Progress (amps/progress.py, as `amps run` shows it) goes to the error output: on a terminal a
live bar; elsewhere (piped, to a file) a plain line at the start and every PIPED_PROGRESS_S,
and the bar once as it ends; ``--no-progress`` shows neither.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from amps.progress import PIPED_PROGRESS_S, PipedLines, progress_bar, stderr_console
from schemas import DecodeError, check_id, decode_any
from schemas.keys import InvalidIdError
from services.recorder.store import STORE_NAME, Store, StoreError

MAX_GAP_S = 2.0


@dataclass
class ReplayResult:
    published: int = 0
    skipped: int = 0
    total: int = 0
    interrupted: bool = False


def store_path(path: Path) -> Path:
    return path / STORE_NAME if path.is_dir() else path


def rekey(key: str, study: str | None) -> str:
    """`key` with its study segment (``amps/<study>/...``) replaced by `study`."""
    if study is None:
        return key
    parts = key.split("/", 2)
    return "/".join([parts[0], study, *parts[2:]]) if len(parts) == 3 else key


def message_count(store: Store) -> int:
    """The messages a replay of `store` goes through: its rows but the liveliness ones."""
    return store.count() - store.count("alive.join") - store.count("alive.leave")


def replay(
    store: Store,
    publish: Callable[[str, bytes], bool],
    speed: float = 1.0,
    max_gap_s: float = MAX_GAP_S,
    study: str | None = None,
    progress: Callable[[int], None] | None = None,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> ReplayResult:
    """Publish every stored message with `publish(key, payload)` (False: skipped), paced."""
    result = ReplayResult(total=message_count(store))
    previous: float | None = None
    due = clock()
    try:
        for _seq, received_at, key, kind, payload in store.iter_messages():
            if kind.startswith("alive."):
                continue
            if speed > 0 and previous is not None:
                gap = max(0.0, received_at - previous) / speed
                due += min(gap, max_gap_s)
                wait = due - clock()
                if wait > 0:
                    sleep(wait)
                elif wait < -max_gap_s:
                    due = clock()  # far behind (a slow subscriber): do not rush to catch up
            previous = received_at
            if publish(rekey(key, study), payload.encode()):
                result.published += 1
            else:
                result.skipped += 1
            if progress is not None:
                progress(result.published + result.skipped)
    except KeyboardInterrupt:
        result.interrupted = True
    return result


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    from services.bus import add_zenoh_arguments

    parser.description = (
        "Re-publish a recorded study on the bus at its own pace (or faster), so a console or "
        "any subscriber can watch it again."
    )
    parser.add_argument("store", type=Path, help=f"a run folder or its {STORE_NAME}")
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="pace: 1 as recorded, 2 twice as fast, 0 as fast as possible (default: 1)",
    )
    parser.add_argument(
        "--max-gap",
        type=float,
        default=MAX_GAP_S,
        help=f"longest pause between two messages, in seconds (default: {MAX_GAP_S})",
    )
    parser.add_argument("--study", help="publish under this study id instead of the recorded one")
    parser.add_argument(
        "--no-progress",
        action="store_true",
        help="show no progress: neither the live bar of messages replayed (on a terminal) nor "
        f"the line of progress every {PIPED_PROGRESS_S:.0f} s (when the output is not a "
        "terminal: piped, to a file, CI); errors and the count replayed are still printed",
    )
    add_zenoh_arguments(parser)


def replay_main(args: argparse.Namespace) -> int:
    """`amps replay`: 0 when every message went out, 130 on Ctrl-C, 2 on a bad store."""
    from services.bus import Bus, ZenohOptions

    if args.speed < 0 or args.max_gap < 0:
        print("error: --speed and --max-gap must be >= 0", file=sys.stderr)
        return 2
    try:
        if args.study is not None:
            check_id(args.study, "study id")
        store = Store.open_readonly(store_path(args.store))
    except (StoreError, InvalidIdError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with store:
        study = args.study or store.meta().get("study") or "replay"
        with Bus(ZenohOptions.from_args(args), study, "replay", "replay") as bus:

            def publish(key: str, payload: bytes) -> bool:
                try:
                    bus.publish(key, decode_any(payload))
                except DecodeError:
                    return False
                return True

            result = _replay_with_progress(store, publish, args, study)
    print(
        f"replayed {result.published} of {result.total} messages"
        + (f" ({result.skipped} skipped: not decodable)" if result.skipped else "")
        + (" (interrupted)" if result.interrupted else "")
    )
    return 130 if result.interrupted else 0


def _replay_with_progress(
    store: Store, publish: Callable[[str, bytes], bool], args: argparse.Namespace, study: str
) -> ReplayResult:
    """`replay`, with its progress on the error output (see the module's docstring)."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    console, show = stderr_console(), not args.no_progress
    total = message_count(store)
    lines = PipedLines(console, show)
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("messages"),
        TimeElapsedColumn(),
    )

    def line(done: int) -> str:
        return f"replay of {study}: {done}/{total} messages"

    with progress_bar(*columns, console=console, show=show) as bar:
        task = bar.add_task(f"replay of {study}", total=max(1, total))
        lines.say(line(0))

        def progress(done: int) -> None:
            if done % 50 == 0:
                bar.update(task, completed=done)
            lines.say(line(done))

        result = replay(store, publish, args.speed, args.max_gap, args.study, progress=progress)
        bar.update(task, completed=result.published + result.skipped)
    return result


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="amps replay")
    add_replay_arguments(parser)
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(argparse.ArgumentParser(prog=prog) if prog else None)
    return replay_main(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
