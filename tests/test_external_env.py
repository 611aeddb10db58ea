"""A study whose environments an outside program serves (`[sim] kind = "external"`): `amps run
--listen` starts everything but the simulator, writes the environment's Zenoh configuration,
and waits; the example environment (examples/outside_env.py: zenoh and the standard library
only) joins with it, and the study's episodes are those of the built-in simulator, exactly."""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import json
import signal
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import zenoh

from amps.launcher import SIM_CONFIG, Launcher, check_environments, write_sim_config
from schemas.study import StudyFileError, parse_study
from services.sim.envs import make_task
from services.sim.messages import description_of, model_of
from tests.endpoints import amps_listening
from tests.helpers import (
    ROOT,
    WAIT_S,
    amps,
    own_study_id,
    processes_with,
    running_example,
    wait_until,
)

EXAMPLE = ROOT / "examples" / "outside_env.py"
CONDITIONS = ("q_learning", "policy_shaping", "active_amps")


def study_text(study_id: str, episodes: int, sim: str = "", extra: str = "") -> str:
    groups = "".join(f'[[robots]]\ncondition = "{c}"\n' for c in CONDITIONS)
    return f"""
[study]
id = "{study_id}"
episodes = {episodes}
seed = 7
[env]
id = "FrozenLake-v1"
kwargs = {{ is_slippery = false }}
{sim}
[teacher]
kind = "oracle"
policy = "optimal"
{groups}{extra}"""


def raw_study(sim: dict[str, Any] | None = None, **more: Any) -> dict[str, Any]:
    raw: dict[str, Any] = {
        "study": {"id": "s"},
        "env": {"id": "FrozenLake-v1", "kwargs": {"is_slippery": False}},
        "robots": [{"condition": "policy_shaping"}],
        **more,
    }
    if sim is not None:
        raw["sim"] = sim
    return raw


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("xenv")


def example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("outside_env", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_external_is_a_sim_kind_and_the_launcher_starts_no_simulator() -> None:
    spec = parse_study(raw_study({"kind": "external"}))
    assert spec.sim.kind == "external"
    assert spec.repeatable, "an oracle study repeats exactly whoever serves the environment"
    plan = Launcher(spec, None, Path("unused")).local_plan("tcp/127.0.0.1:7450")
    assert [role for _, role, _, _ in plan] == ["recorder", "teacher", "robot"]
    builtin = parse_study(raw_study())
    assert builtin.sim.kind == "builtin"
    plan = Launcher(builtin, None, Path("unused")).local_plan("tcp/127.0.0.1:7450")
    assert [role for _, role, _, _ in plan] == ["recorder", "sim", "teacher", "robot"]


@pytest.mark.parametrize(
    ("sim", "expected"),
    [
        ({"kind": "outside"}, "sim.kind: Input should be 'builtin' or 'external'"),
        ({"kind": "external", "name": "bridge"}, "sim.name: unknown field"),
        ("external", "sim: Input should be a valid dictionary"),
    ],
)
def test_a_wrong_sim_table_is_named(sim: Any, expected: str) -> None:
    with pytest.raises(StudyFileError) as err:
        parse_study(raw_study(sim), "study.toml")
    assert expected in str(err.value)


def test_an_outside_environment_across_hosts_is_refused_in_the_study_file() -> None:
    hosts = {"lab": {"address": "127.0.0.1", "router": True, "services": ["sim"]}}
    with pytest.raises(StudyFileError) as err:
        parse_study(raw_study({"kind": "external"}, hosts=hosts), "study.toml")
    assert "one machine only" in str(err.value) and "[hosts]" in str(err.value)


def test_the_inprocess_engine_refuses_an_outside_environment(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text(study_text("xenv-inproc", 1, '[sim]\nkind = "external"'), encoding="utf-8")
    runs = tmp_path / "runs"
    out = amps("run", str(study), "--engine", "inprocess", "--runs", str(runs), "--no-progress")
    assert out.returncode == 1, out.stdout + out.stderr
    said = out.stdout + out.stderr
    assert "runs the built-in simulator only" in said and "Traceback" not in said


def test_the_sim_configuration_is_a_loopback_client_zenoh_reads(tmp_path: Path) -> None:
    spec = parse_study(raw_study({"kind": "external"}))
    path = write_sim_config(tmp_path, spec, "tcp/127.0.0.1:7450")
    assert path == tmp_path / SIM_CONFIG
    conf = zenoh.Config.from_file(str(path))  # read as the environment reads it
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7450"]
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_the_example_serves_the_built_in_task_description_and_model() -> None:
    """The example's table is the built-in sim's FrozenLake 4x4 without slipping, field by
    field (all but the send time)."""
    env = example()
    task = make_task("FrozenLake-v1", seed=1, is_slippery=False)

    def same(ours: dict[str, Any], theirs: Any) -> None:
        theirs = theirs.model_dump(mode="json")
        assert {k: v for k, v in ours.items() if k != "sent_at"} == {
            k: v for k, v in theirs.items() if k != "sent_at"
        }

    same(env.description("r"), description_of(task, "r", "FrozenLake-v1"))
    same(env.model("r"), model_of(task, "r"))
    envs = env.Environments()
    request = {"env_id": "FrozenLake-v1", "env_kwargs": {"is_slippery": False}}
    assert envs.describe("r", request)["type"] == "env.description"
    assert envs.describe("r", {"env_id": "Taxi-v3"})["code"] == "bad_request"
    assert envs.step("r", {"action": 1})["code"] == "not_started"
    assert envs.step("nobody", {"action": 1})["code"] == "unknown_robot"
    assert envs.reset("r", {})["state"] == task.reset()
    for action in (1, 1, 2, 3, 9):
        ours = envs.step("r", {"action": action})
        if action == 9:
            assert ours["code"] == "invalid_action"
            continue
        out = task.step(action)
        assert (ours["state"], ours["reward"], ours["terminated"], ours["hazard"]) == (
            out.next_state,
            out.reward,
            out.terminated,
            out.hazard,
        )


def _episodes(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "episodes.csv").open(encoding="utf-8") as f:
        rows = [{k: v for k, v in row.items() if k != "wall_time_s"} for row in csv.DictReader(f)]
    return sorted(rows, key=lambda r: (r["robot"], int(r["episode"])))


@contextlib.contextmanager
def outside_env(config: Path, study_id: str, folder: Path) -> Iterator[subprocess.Popen[bytes]]:
    """The example environment, joining with `config` (its output in `folder`/env.out); killed
    by its pid if it still runs when the block ends, also when the test fails."""
    args = ["--config", str(config), "--study", study_id]
    with running_example(EXAMPLE, args, folder / "env.out") as proc:
        yield proc


def sim_config(runs: Path, study_id: str) -> Callable[[], list[Path]]:
    """The environment's Zenoh configurations `amps run` has written into `runs` so far."""
    return lambda: list(runs.glob(f"{study_id}/*/{SIM_CONFIG}"))


@pytest.mark.e2e
def test_an_outside_environment_gives_the_built_in_simulators_episodes(
    tmp_path: Path, study_id: str
) -> None:
    episodes = 6
    builtin = tmp_path / "builtin.toml"
    builtin.write_text(study_text(study_id, episodes), encoding="utf-8")
    outside = tmp_path / "outside.toml"
    outside.write_text(study_text(study_id, episodes, '[sim]\nkind = "external"'), "utf-8")
    runs_a, runs_b = tmp_path / "runs-builtin", tmp_path / "runs-outside"
    first = amps("run", str(builtin), "--runs", str(runs_a), "--no-progress", timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr

    args = ["run", str(outside), "--runs", str(runs_b), "--no-progress", "--listen"]
    with contextlib.ExitStack() as hold:
        found = sim_config(runs_b, study_id)
        study_proc, _ = amps_listening(hold, lambda endpoint: [*args, endpoint], found)
        [run_b] = [p.parent for p in found()]
        assert not list((run_b / "logs").glob("sim*")), "no simulator started"
        with outside_env(run_b / SIM_CONFIG, study_id, tmp_path) as env:
            out, _ = study_proc.communicate(timeout=300)
            assert study_proc.returncode == 0, out
            # the study over, the launcher's token goes and the environment ends by itself
            assert env.wait(timeout=WAIT_S) == 0, (tmp_path / "env.out").read_text()
    assert "an outside environment may join" in out and "the environment joined" in out
    said = (tmp_path / "env.out").read_text()
    assert "the study is over; 3 robots" in said, said
    [run_a] = list((runs_a / study_id).iterdir())
    rows_a, rows_b = _episodes(run_a), _episodes(run_b)
    assert len(rows_a) == len(CONDITIONS) * episodes
    assert any(float(r["return"]) > 0 for r in rows_a), "robots reached the goal"
    assert all(r["normalised_return"] for r in rows_a), "the oracle's policy came from env.model"
    assert rows_b == rows_a
    assert not processes_with(study_id), "processes left behind"


@pytest.mark.e2e
def test_ctrl_c_while_waiting_for_the_environment_stops_the_study_cleanly(
    tmp_path: Path, study_id: str
) -> None:
    study = tmp_path / "outside.toml"
    study.write_text(study_text(study_id, 2, '[sim]\nkind = "external"'), encoding="utf-8")
    runs = tmp_path / "runs"
    args = ["run", str(study), "--runs", str(runs), "--no-progress", "--listen"]
    with contextlib.ExitStack() as hold:
        found = sim_config(runs, study_id)
        study_proc, _ = amps_listening(hold, lambda endpoint: [*args, endpoint], found)
        [config] = found()
        # the launcher waits for the sim once its own services are up: watch their tokens
        with zenoh.open(zenoh.Config.from_file(str(config))) as session:

            def services_up() -> bool:
                replies = session.liveliness().get(f"amps/{study_id}/alive/**", timeout=0.5)
                up = {str(r.ok.key_expr).split("/", 3)[-1] for r in replies if r.ok is not None}
                return {"recorder/recorder", "teacher/oracle", "trainer/trainer"} <= up

            wait_until(services_up, "the study's services")
        study_proc.send_signal(signal.SIGINT)
        out, _ = study_proc.communicate(timeout=WAIT_S)
    assert study_proc.returncode == 130, out
    assert "interrupted" in out and "Traceback" not in out
    run_dir = config.parent
    assert not list((run_dir / "logs").glob("learner-*")), "no robot started"
    assert not processes_with(study_id), "processes left behind"


def test_the_built_in_task_check_is_left_to_the_outside_environment() -> None:
    """A bridge to a real robot names its own environment: no built-in check refuses it."""
    raw = raw_study({"kind": "external"})
    raw["env"] = {"id": "lab/ArmOnTable-v0", "kwargs": {"speed": 0.2}}
    check_environments(parse_study(raw), "study.toml")
    raw.pop("sim")
    with pytest.raises(StudyFileError, match=r"env\.id"):
        check_environments(parse_study(raw), "study.toml")
