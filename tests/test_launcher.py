"""The launcher's waits: a slow machine is waited for, a service that never comes up is named."""

from __future__ import annotations

import io
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from amps import cli
from amps import launcher as launcher_module
from amps.launcher import Launcher, StudyFailed, check_environments, run_study_file
from amps.sweep import default_parallel
from schemas.study import StudyFileError, parse_study


class SlowBus:
    """Liveliness as a slow machine shows it: the trainer comes up on the third look."""

    def __init__(self, up_after: int | None) -> None:
        self.looks = 0
        self.up_after = up_after

    def wait_alive(
        self, needed: set[str], timeout: float, between: Callable[[], None] | None = None
    ) -> set[str]:
        self.looks += 1
        if between is not None:
            between()
        if self.up_after is not None and self.looks >= self.up_after:
            return set()
        return {"trainer/trainer"} & needed


class Procs:
    log_dir = Path("logs")
    checks = 0

    def check(self) -> None:
        self.checks += 1


def launcher(tmp_path: Path) -> tuple[Launcher, io.StringIO]:
    spec = parse_study({"study": {"id": "w"}, "robots": [{"condition": "q_learning"}]})
    text = io.StringIO()
    return Launcher(spec, None, tmp_path, console=Console(file=text, width=200)), text


def test_a_slow_service_is_waited_for_and_named_while_it_starts(tmp_path: Path) -> None:
    run, text = launcher(tmp_path)
    bus: Any = SlowBus(up_after=2)
    run._wait_for_services(bus, Procs(), {"sim/sim", "trainer/trainer"})  # type: ignore[arg-type]
    assert "waiting for trainer/trainer" in text.getvalue()
    assert "services up after" in text.getvalue()


def test_a_service_that_never_comes_up_fails_the_study_by_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(launcher_module, "STARTUP_LIMIT_S", 0.0)
    run, _ = launcher(tmp_path)
    bus: Any = SlowBus(up_after=None)
    with pytest.raises(StudyFailed, match="trainer/trainer"):
        run._wait_for_services(bus, Procs(), {"trainer/trainer"})  # type: ignore[arg-type]


def test_a_sweep_of_separate_processes_runs_fewer_points_at_once() -> None:
    assert default_parallel("processes") <= max(1, default_parallel("inprocess") // 2)


def test_partial_results_take_the_episodes_only_the_store_heard(tmp_path: Path) -> None:
    """An interrupted study's results merge the episode summaries the recorder stored but the
    launcher had not heard; one it heard is kept as heard, and the robot's episodes come in
    order."""
    from amps.inprocess import Engine, StoreWriter
    from amps.launcher import STORE_NAME
    from schemas.messages import EpisodeSummary

    spec = parse_study(
        {"study": {"id": "merge", "episodes": 6}, "robots": [{"condition": "q_learning"}]}
    )
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    store = StoreWriter(run_dir / STORE_NAME, spec.study.id)
    heard: list[EpisodeSummary] = []
    Engine(spec, store).run_robot(spec.robot_runs()[0], heard.append)
    store.close()
    run = Launcher(spec, None, tmp_path, console=Console(file=io.StringIO()))
    kept = heard[2].model_copy(update={"return_": 123.0})
    run.collector.on_episode(kept, "")  # the launcher heard one episode, its own copy
    run._episodes_from_store(run_dir)
    [robot] = run.collector.episodes
    merged = run.collector.episodes[robot]
    assert sorted(merged) == [e.episode for e in heard]
    assert merged[kept.episode].return_ == 123.0
    assert [merged[e.episode].steps for e in heard if e is not heard[2]] == [
        e.steps for e in heard if e is not heard[2]
    ]


CARTPOLE_STUDY = """
[study]
id = "cart"
episodes = 3
[env]
id = "CartPole-v1"
[[robots]]
condition = "q_learning"
"""


def test_check_and_run_refuse_a_task_the_sim_cannot_serve_up_front(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`amps check` and `amps run` refuse a study of CartPole (a Box observation space) alike:
    exit 2, one line, nothing started, no run folder."""
    monkeypatch.setattr(cli, "stop_on_signals", lambda: None)
    path = tmp_path / "cart.toml"
    path.write_text(CARTPOLE_STUDY, encoding="utf-8")
    runs = tmp_path / "runs"
    for argv in (["check", str(path)], ["run", str(path), "--runs", str(runs)]):
        assert cli.main(argv) == 2
        out = capsys.readouterr().out
        assert out.startswith(f"error: {path}: env.id: 'CartPole-v1': its observation space")
        assert out.count("\n") == 1 and "Box(" not in out
    for engine in ("processes", "inprocess"):
        with pytest.raises(StudyFileError, match="not Discrete"):
            run_study_file(path, runs, engine=engine)  # type: ignore[arg-type]
    assert not runs.exists()


def test_run_refuses_an_env_kwarg_the_environment_does_not_take_up_front(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`amps run` makes the check `amps check` makes: a keyword argument the environment's
    constructor does not take is named, with the env, in one line (exit 2) before any robot
    starts: no run folder, no traceback."""
    monkeypatch.setattr(cli, "stop_on_signals", lambda: None)
    path = tmp_path / "kw.toml"
    path.write_text(
        '[study]\nid = "kw"\nepisodes = 2\n[env]\nid = "FrozenLake-v1"\n'
        'kwargs = { is_slippery = false, not_a_kwarg = 1 }\n[[robots]]\ncondition = "q_learning"\n',
        encoding="utf-8",
    )
    runs = tmp_path / "runs"
    argvs = (["check", str(path)], ["run", str(path), "--runs", str(runs), "--engine", "inprocess"])
    for argv in argvs:
        assert cli.main(argv) == 2
        out = capsys.readouterr().out
        assert out.startswith(
            f"error: {path}: env.kwargs: 'FrozenLake-v1' takes no keyword argument 'not_a_kwarg' "
            "(it takes desc, map_name, is_slippery"
        )
        assert out.count("\n") == 1 and "Traceback" not in out
    assert not runs.exists()


def test_the_environment_check_names_the_group_and_field() -> None:
    spec = parse_study(
        {
            "study": {"id": "kw"},
            "robots": [
                {"condition": "q_learning"},
                {
                    "condition": "q_learning",
                    "id": "lake",
                    "env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "9x9"}},
                },
            ],
        }
    )
    with pytest.raises(StudyFileError, match=r"^kw: robots\.1\.env\.kwargs: 'FrozenLake-v1'"):
        check_environments(spec, "kw")
    check_environments(spec, "kw", arguments=False)  # the sim names refused kwargs itself
    bad_id = parse_study(
        {"study": {"id": "b"}, "robots": [{"condition": "q_learning", "env": {"id": "Nope-v0"}}]}
    )
    with pytest.raises(StudyFileError, match=r"^b: robots\.0\.env\.id: unknown environment"):
        check_environments(bad_id, "b", arguments=False)


def test_check_says_one_robot_and_one_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "one.toml"
    path.write_text(
        '[study]\nid = "one"\nepisodes = 1\n[[robots]]\ncondition = "q_learning"\n',
        encoding="utf-8",
    )
    assert cli.main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"{path}: valid; 1 robot:" in out and "(1 episode)" in out
    assert [cli.count(n, "point") for n in (0, 1, 2)] == ["0 points", "1 point", "2 points"]


def test_check_says_when_a_late_robot_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "late.toml"
    path.write_text(
        '[study]\nid = "late"\nepisodes = 2\n[trainer]\nscope = "teacher"\n'
        '[[robots]]\ncondition = "active_amps"\n'
        '[[robots]]\nid = "late"\ncondition = "active_amps"\nstart_after_actions = 40\n',
        encoding="utf-8",
    )
    assert cli.main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "(2 episodes; starts once each teammate took 50 actions)" in out  # 2 snapshots of 25


def test_check_says_how_a_teacher_of_limited_time_serves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "busy.toml"
    path.write_text(
        '[study]\nid = "busy"\nepisodes = 2\n[teacher]\nanswer_actions = 1\n'
        'allocation = "value"\n[[robots]]\ncondition = "active_amps"\ncount = 3\n'
        '[[robots]]\ncondition = "q_learning"\n',
        encoding="utf-8",
    )
    assert cli.main(["check", str(path)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert (
        "teacher oracle: one teacher for 3 robots, each answer taking 1 action of the fleet's "
        "time; its queue served by value, an item expiring after 30 actions"
    ) in out


def test_a_service_stopped_before_it_handles_the_stop_itself_ends_quietly(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from services.bus.service import run_main

    def opening_its_session() -> int:
        raise KeyboardInterrupt("signal 15")

    with caplog.at_level("INFO"):
        assert run_main(opening_its_session) == 130
    assert "interrupted (signal 15)" in caplog.text and "Traceback" not in caplog.text
    assert run_main(lambda: 0) == 0


ONE_ROBOT_STUDY = '[study]\nid = "one"\nepisodes = 3\n[[robots]]\ncondition = "q_learning"\n'


@pytest.mark.parametrize("flag", [[], ["--no-progress"]])
def test_run_not_on_a_terminal_says_progress_in_plain_lines_or_none(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    flag: list[str],
) -> None:
    """Piped (here: captured), `amps run` draws no live bar (no carriage return, no escape
    code) but says a plain line of progress every PIPED_PROGRESS_S (here: at each episode);
    --no-progress says none, and still prints the results."""
    import amps.progress

    monkeypatch.setattr(cli, "stop_on_signals", lambda: None)
    monkeypatch.setattr(amps.progress, "PIPED_PROGRESS_S", 0.0)
    path = tmp_path / "one.toml"
    path.write_text(ONE_ROBOT_STUDY, encoding="utf-8")
    argv = ["run", str(path), "--engine", "inprocess", "--runs", str(tmp_path / "runs"), *flag]
    assert cli.main(argv) == 0
    said = capsys.readouterr()
    assert "\r" not in said.err + said.out and "\x1b" not in said.err + said.out
    assert "q_learning (1)" in said.out  # the results table
    progress = [line for line in said.err.splitlines() if "episodes" in line]
    if flag:
        assert progress == []
    else:
        lines = [f"one: {n}/3 episodes, 0 labels" for n in range(4)]
        assert progress[:4] == lines  # the first at once, then one per episode here
        assert "3/3 episodes" in progress[-1]  # rich's bar, drawn once as it ends


def test_a_free_port_taken_before_the_study_listens_is_replaced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = parse_study(
        {"study": {"id": "port", "episodes": 2}, "robots": [{"condition": "q_learning"}]}
    )
    text = io.StringIO()
    with socket.socket() as held:  # the port found free, taken by another program since
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken = f"tcp/127.0.0.1:{held.getsockname()[1]}"
        found = iter([taken])
        real = launcher_module.free_tcp_endpoint
        monkeypatch.setattr(
            launcher_module, "free_tcp_endpoint", lambda: next(found, None) or real()
        )
        result = Launcher(spec, None, tmp_path, console=Console(file=text, width=200)).run()
    said = text.getvalue()
    assert "listens on tcp/127.0.0.1:" in said and taken not in said, said
    assert (result.run_dir / "episodes.csv").exists()
