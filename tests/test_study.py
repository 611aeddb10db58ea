"""Study files: the shipped ones load, and every mistake names its file and field."""

from __future__ import annotations

from pathlib import Path

import pytest

from schemas.study import StudyFileError, load_study, parse_study

ROOT = Path(__file__).resolve().parents[1]
STUDIES = sorted((ROOT / "deploy" / "studies").glob("*.toml"))


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.name)
def test_shipped_studies_are_valid(path: Path) -> None:
    spec = load_study(path)
    assert spec.robot_runs()


def test_groups_expand_into_seeded_robots() -> None:
    spec = parse_study(
        {
            "study": {"id": "s", "seed": 10, "episodes": 7},
            "teacher": {},
            "learner": {"tau": 0.3},
            "robots": [
                {"condition": "q_learning", "count": 2},
                {"condition": "policy_shaping", "id": "ps", "learner": {"tau": 0.1}, "episodes": 3},
            ],
        }
    )
    runs = spec.robot_runs()
    assert [r.robot for r in runs] == ["q-learning-0", "q-learning-1", "ps-0"]
    assert [r.seed for r in runs] == [10, 11, 12]
    assert [r.learner.tau for r in runs] == [0.3, 0.3, 0.1]
    assert [r.episodes for r in runs] == [7, 7, 3]
    assert [r.teacher for r in runs] == [None, None, "oracle"]


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('[study]\nid = "x"\n[[robots]]\ncondition = "q_lerning"\n', "robots.0.condition"),
        ('[study]\nid = "x"\nepisods = 3\n[[robots]]\ncondition = "q_learning"\n', "episods"),
        ('[study]\nid = "x"\n', "robots"),
        ('[study]\nid = "a/b"\n[[robots]]\ncondition = "q_learning"\n', "study.id"),
        (
            '[study]\nid = "x"\n[learner]\nconsistency = 1.0\n'
            '[[robots]]\ncondition = "q_learning"\n',
            "learner.consistency",
        ),
        (
            '[study]\nid="x"\n[[robots]]\ncondition="q_learning"\n[[robots]]\ncondition="q_learning"\n',
            "robot ids repeat",
        ),
        ("[study\nid = 1", "not valid TOML"),
        (
            '[study]\nid = "x"\n[[robots]]\ncondition = "q_learning"\nlearner = {tau = -1}\n',
            "tau",
        ),
    ],
)
def test_bad_study_files_name_the_file_and_field(tmp_path: Path, text: str, expected: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(StudyFileError) as info:
        load_study(path)
    message = str(info.value)
    assert str(path) in message
    assert expected in message


def test_missing_study_file(tmp_path: Path) -> None:
    with pytest.raises(StudyFileError, match="no such study file"):
        load_study(tmp_path / "nope.toml")


def test_robots_that_need_a_teacher_get_the_oracle_when_the_study_names_none() -> None:
    spec = parse_study({"study": {"id": "x"}, "robots": [{"condition": "policy_shaping"}]})
    assert spec.teacher is not None and spec.teacher.kind == "oracle"
    alone = parse_study({"study": {"id": "x"}, "robots": [{"condition": "q_learning"}]})
    assert alone.teacher is None


def test_a_study_whose_robots_need_a_teacher_names_the_table_to_add() -> None:
    """Without the default oracle (groups given as models skip it), the check says which table
    is missing, `[teacher]`, printed as text (not taken for markup: `amps check` escapes it)."""
    import io

    from rich.console import Console
    from rich.markup import escape

    from schemas.study import RobotGroup, StudySpec

    with pytest.raises(ValueError, match=r"needs a teacher: add a \[teacher\] table") as caught:
        StudySpec.model_validate(
            {"study": {"id": "x"}, "robots": [RobotGroup(condition="policy_shaping")]}
        )
    out = io.StringIO()
    Console(file=out, width=200).print(escape(str(caught.value)), highlight=False)
    assert "add a [teacher] table" in out.getvalue()


def test_the_trainers_defaults_are_the_studys() -> None:
    from schemas.study import LearnerParams, TrainerSpec
    from services.trainer.cli import build_parser
    from services.trainer.model import DEFAULT_CLASSIFIER

    assert TrainerSpec().classifier == DEFAULT_CLASSIFIER
    args = build_parser().parse_args(["--study", "x"])
    assert args.threshold == LearnerParams().confidence_threshold
