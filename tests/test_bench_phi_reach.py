"""The φ reach bench: what it measures, on a small task, and its refusals of bad input."""

from __future__ import annotations

import pytest

from bench.bench_phi_reach import TASKS, Probe, main


def test_a_consistent_teacher_s_many_labels_teach_phi_the_policy() -> None:
    probe = Probe(TASKS["frozenlake"])
    assert probe.mask.shape == probe.truth.shape and probe.mask.any()
    few = probe.measure("bagging", 3, c=0.9, consistency=1.0, seed=0)
    many = probe.measure("bagging", 600, c=0.9, consistency=1.0, seed=0)
    assert many.accuracy == 1.0 and many.greedy == 1.0 and many.accuracy_sure == 1.0
    assert many.sure > few.sure
    assert 0 < many.base < 1


def test_the_bench_prints_a_row_per_classifier_and_count(
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = ["--tasks", "frozenlake", "--labels", "5,20", "--classifiers", "knn,logistic"]
    assert main([*args, "--seeds", "1"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line[:4] in ("knn ", "logi")]
    assert len(rows) == 4


@pytest.mark.parametrize(
    "bad",
    [
        ["--tasks", "chess"],
        ["--labels", "ten"],
        ["--classifiers", "forest"],
        ["--seeds", "0"],
        ["--c", "1.5"],
        ["--consistency", "0.2"],
    ],
)
def test_bad_input_is_refused_with_a_message(
    bad: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stop:
        main(bad)
    assert stop.value.code == 2
    assert "error" in capsys.readouterr().err
