"""The shipped studies' numbers stay put: the first robot of each condition of every oracle study
in deploy/studies/ gives, in process and for a short run, the episodes.csv rows (every column
but the wall-clock time) kept in tests/data/study-episodes/.

Rewrite the golden files only when a change is meant to change what a study measures:
``.venv/bin/python -m tests.test_task_studies [EPISODES] [DIR]``.
"""

from __future__ import annotations

import csv
import io
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "deploy" / "studies"
GOLDEN = Path(__file__).resolve().parent / "data" / "study-episodes"
EPISODES = 30
SLOW_STUDIES = frozenset({"blocks"})
"""Studies whose short run takes more than a few seconds (an Active AMPS robot on the blocks
task fits a bagging model to each of its labels: ~15 s)."""


def oracle_studies() -> list[Path]:
    """The shipped study files the in-process engine runs (an oracle teacher, or none)."""
    from schemas.study import load_study

    found = []
    for path in sorted(STUDIES.glob("*.toml")):
        spec = load_study(path)
        if spec.teacher is None or spec.teacher.kind == "oracle":
            found.append(path)
    return found


def first_robots_rows(path: Path, episodes: int) -> str:
    """episodes.csv of the study's first robot of each condition, each run for at most
    ``episodes`` episodes, without the wall-clock column."""
    from amps.inprocess import Engine
    from amps.results import EPISODE_FIELDS, Collector, episode_rows
    from schemas.study import load_study

    spec = load_study(path)
    collector = Collector()
    engine = Engine(spec, lambda key, message: None)
    seen: set[str] = set()
    for run in spec.robot_runs():
        if run.condition in seen:
            continue
        seen.add(run.condition)
        short = run.model_copy(update={"episodes": min(run.episodes, episodes)})
        engine.run_robot(short, lambda summary: collector.on_episode(summary, ""))
    collector.policies.update(engine.policies)
    fields = [f for f in EPISODE_FIELDS if f != "wall_time_s"]
    out = io.StringIO()
    writer = csv.DictWriter(out, fields, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(episode_rows(collector))
    return out.getvalue()


def _check(path: Path) -> None:
    golden = GOLDEN / f"{path.stem}.csv"
    assert first_robots_rows(path, EPISODES) == golden.read_text(encoding="utf-8"), (
        f"{path.name}: its first robots' episodes differ from {golden.relative_to(ROOT)}"
    )


def _ids(paths: list[Path]) -> list[str]:
    return [p.stem for p in paths]


FAST = [p for p in oracle_studies() if p.stem not in SLOW_STUDIES]
SLOW = [p for p in oracle_studies() if p.stem in SLOW_STUDIES]


def test_every_oracle_study_has_a_golden_file() -> None:
    assert sorted(p.stem for p in GOLDEN.glob("*.csv")) == sorted(_ids(FAST + SLOW))


@pytest.mark.parametrize("path", FAST, ids=_ids(FAST))
def test_a_studys_first_robots_give_the_golden_episodes(path: Path) -> None:
    _check(path)


@pytest.mark.slow
@pytest.mark.parametrize("path", SLOW, ids=_ids(SLOW))
def test_a_slow_studys_first_robots_give_the_golden_episodes(path: Path) -> None:
    _check(path)


def main(argv: list[str]) -> None:
    episodes = int(argv[0]) if argv else EPISODES
    out = Path(argv[1]) if len(argv) > 1 else GOLDEN
    out.mkdir(parents=True, exist_ok=True)
    for path in oracle_studies():
        started = time.monotonic()
        (out / f"{path.stem}.csv").write_text(first_robots_rows(path, episodes), "utf-8")
        print(f"{path.stem}: {time.monotonic() - started:.1f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
