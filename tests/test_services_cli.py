"""Every service starts from its part of the study, a spec file `amps run` writes: the file
validates with the model the service reads it with, and a bad one is refused in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import import_module
from pathlib import Path

import pytest

from amps.launcher import Launcher
from schemas.study import (
    LearnerParams,
    RecorderRun,
    RobotRun,
    SimRun,
    StudySpec,
    TeacherRun,
    TrainerRun,
    parse_study,
)

ROOT = Path(__file__).resolve().parents[1]

MODELS = {
    "sim": SimRun,
    "oracle": TeacherRun,
    "trainer": TrainerRun,
    "recorder": RecorderRun,
    "learner": RobotRun,
}
"""Each service's package under services/, and the model of its spec file."""


def study() -> StudySpec:
    return parse_study(
        {
            "study": {"id": "s", "seed": 7},
            "teacher": {"name": "tutor", "consistency": 0.8},
            "learner": {"confidence_threshold": 0.75},
            "trainer": {"classifier": "knn", "options": {"knn_k": 3}},
            "robots": [{"condition": "active_amps"}],
        }
    )


def test_the_launcher_passes_each_service_its_part_of_the_study(tmp_path: Path) -> None:
    spec = study()
    launcher = Launcher(spec, None, tmp_path)
    plan = launcher.local_plan("tcp/127.0.0.1:7450")
    seen = {}
    for process, role, name, _flags in plan:
        argv = launcher.service_argv(role, name, tmp_path)
        module = argv[argv.index("-m") + 1]
        path = Path(argv[argv.index("--spec") + 1])
        assert path == tmp_path / "specs" / f"{process}.json"
        seen[module] = MODELS[module.split(".")[1]].model_validate_json(path.read_text())
        settings = {"--study", "--classifier", "--options", "--threshold", "--store", "--seed"}
        assert not settings & set(argv), argv
    trainer = seen["services.trainer"]
    assert isinstance(trainer, TrainerRun)
    assert trainer.threshold == 0.75 and trainer.trainer == spec.trainer
    assert trainer.teacher == "tutor" and trainer.study == "s"
    teacher = seen["services.oracle"]
    assert isinstance(teacher, TeacherRun)
    assert teacher.teacher == spec.teacher and teacher.seed == 7
    recorder = seen["services.recorder"]
    assert isinstance(recorder, RecorderRun) and recorder.store == tmp_path / "store.sqlite"
    assert seen["services.learner"] == spec.robot_runs()[0]
    assert seen["services.sim"] == SimRun(study="s")


def test_hand_run_defaults_are_the_models() -> None:
    """Flags that a spec file stands for default to the model's field, stated there only."""
    trainer = import_module("services.trainer.cli").build_parser().parse_args([])
    assert (
        trainer.threshold
        == LearnerParams().confidence_threshold
        == TrainerRun.model_fields["threshold"].get_default()
    )
    learner = import_module("services.learner.cli").build_parser().parse_args([])
    run = StudySpec.model_validate({"study": {"id": "x"}, "robots": [{"condition": "amps"}]})
    assert learner.episodes == run.study.episodes and learner.seed == run.study.seed
    assert run.teacher is not None
    assert learner.env == run.env.id and learner.teacher == run.teacher.name
    oracle = import_module("services.oracle.cli").build_parser().parse_args([])
    teacher = run.teacher.model_dump()
    for dest in ("name", "policy", "consistency", "likelihood", "delay_actions", "delay_s"):
        assert getattr(oracle, dest) == teacher[dest], dest
    assert oracle.seed == run.study.seed
    options = import_module("services.trainer.cli").build_parser().parse_args([]).options
    assert json.loads(options) == TrainerRun(study="x").trainer.options


@pytest.mark.parametrize("service", sorted(MODELS))
@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ('{"study": "s", "nonsense": 1}', "nonsense: unknown field"),
        ("not json", "Invalid JSON"),
        ('{"study": "s", "seed": "x"}', "seed: "),
    ],
)
def test_a_bad_spec_file_is_refused_in_one_line(
    service: str,
    content: str,
    expected: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path = tmp_path / "spec.json"
    path.write_text(content)
    main = import_module(f"services.{service}.cli").main
    with pytest.raises(SystemExit) as caught:
        main(["--spec", str(path)])
    assert caught.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert str(path) in err[0] and expected in err[0], err[0]


@pytest.mark.parametrize("service", sorted(MODELS))
def test_a_setting_given_both_in_the_file_and_as_a_flag_is_refused(
    service: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = study()
    launcher = Launcher(spec, None, tmp_path)
    role = {"oracle": "teacher", "learner": "robot"}.get(service, service)
    name = spec.robot_runs()[0].robot if role == "robot" else ""
    argv = launcher.service_argv(role, name, tmp_path)
    path = argv[argv.index("--spec") + 1]
    main = import_module(f"services.{service}.cli").main
    with pytest.raises(SystemExit) as caught:
        main(["--spec", path, "--study", "other"])
    assert caught.value.code == 2
    assert "--study: the --spec file" in capsys.readouterr().err


def test_a_service_process_refuses_a_missing_spec_file_without_a_traceback(
    tmp_path: Path,
) -> None:
    missing = tmp_path / "nowhere.json"
    for service in ("sim", "recorder"):
        done = subprocess.run(
            [sys.executable, "-m", f"services.{service}", "--spec", str(missing)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 2, done.stderr
        assert "Traceback" not in done.stderr
        assert f"{missing}: cannot read it" in done.stderr
