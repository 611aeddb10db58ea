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
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import zenoh

from amps.hosts import HostsError, init_security, place, plan_host, write_insecure_configs
from amps.launcher import (
    SIM_CONFIG,
    Launcher,
    check_environments,
    copy_sim_config,
    write_sim_config,
)
from schemas.study import StudyFileError, parse_study
from services.bus.config import CLIENT_CONNECT_TIMEOUT_MS, CLIENT_RETRY
from services.recorder.store import STORE_NAME, Store
from services.sim.envs import make_task
from services.sim.messages import description_of, model_of
from tests.endpoints import amps_listening
from tests.helpers import (
    ROOT,
    WAIT_S,
    amps,
    own_study_id,
    processes_with,
    running_amps,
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
    told = {role: "--wait-for-join" in flags for _, role, _, flags in plan}
    assert not any(told.values())
    outside = Launcher(spec, None, Path("unused")).local_plan("tcp/127.0.0.1:7450")
    for _, role, _, flags in outside:  # on one machine too: they wait for it if it leaves
        assert ("sim/sim" in flags) == (role == "robot")


@pytest.mark.parametrize("outside", [True, False])
def test_a_robot_waits_for_an_outside_environment_however_long_it_is_away(
    outside: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    from services.bus import RequestTimeout
    from services.learner import service

    asked: list[float] = []

    def describe(_bus: object, _run: object, wait_s: float) -> None:
        asked.append(wait_s)
        if len(asked) < 5:  # away for five waits: far past SIM_RECOVERY_WAIT_S in all
            raise RequestTimeout("no simulator")

    monkeypatch.setattr(service, "describe", describe)
    [run] = parse_study(raw_study({"kind": "external"})).robot_runs()
    env = object.__new__(service.BusEnv)  # recover needs no session of its own here
    env.bus, env.spec, env.outside = None, run, outside  # type: ignore[assignment]
    if outside:
        env.recover(RuntimeError("lost"))
        assert asked == [service.JOIN_NOTICE_S] * 5
    else:
        with pytest.raises(RequestTimeout):
            env.recover(RuntimeError("lost"))
        assert asked == [service.SIM_RECOVERY_WAIT_S]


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


HOSTS = {
    "lab": {"address": "127.0.0.1", "router": True, "services": ["recorder", "teacher"]},
    "bench": {"address": "127.0.0.2", "services": ["sim"], "robots": ["*"]},
}


def test_across_hosts_the_robots_wait_for_the_outside_environment_however_long(
    tmp_path: Path,
) -> None:
    """The study's hosts place the sim on the host whose security folder holds the outside
    environment's configuration; no host starts a simulator, and the robots wait for the
    environment to join as they do for an outside teacher (--wait-for-join)."""
    spec = parse_study(raw_study({"kind": "external"}, hosts=HOSTS), "study.toml")
    assert spec.hosts is not None
    write_insecure_configs(spec, spec.hosts, tmp_path)
    bench = plan_host(spec, spec.hosts, "bench", tmp_path / "hosts" / "bench", secure=False)
    assert bench.joins == ["sim/sim"]
    assert "sim/sim" not in bench.wait_for and "teacher/oracle" in bench.wait_for
    assert [s.principal.role for s in bench.services] == ["sim", "robot"]
    share = Launcher(spec, None, tmp_path)._host_share(bench, tmp_path)
    [robot] = [s for s in share.plan if s.role == "robot"]
    assert robot.flags[-2:] == ["--wait-for-join", "sim/sim"]
    config = tmp_path / SIM_CONFIG  # the environment's own, copied into the run folder
    conf = zenoh.Config.from_file(str(config))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    # it waits for the router, and tries it again, as the study's own services do
    assert json.loads(conf.get_json("connect/timeout_ms")) == CLIENT_CONNECT_TIMEOUT_MS
    assert json.loads(conf.get_json("connect/retry")) == CLIENT_RETRY
    lab = plan_host(spec, spec.hosts, "lab", tmp_path / "hosts" / "lab", secure=False)
    assert not lab.robots and not [s for s in lab.services if s.principal.role == "sim"]


def test_a_study_across_hosts_that_places_no_sim_is_told_where_the_environment_joins() -> None:
    hosts = {"lab": {**HOSTS["lab"], "robots": ["*"]}}
    spec = parse_study(raw_study({"kind": "external"}, hosts=hosts))
    assert spec.hosts is not None
    with pytest.raises(HostsError) as err:
        place(spec, spec.hosts)
    assert "an outside program takes" in str(err.value) and "'sim'" in str(err.value)
    builtin = parse_study(raw_study(hosts=hosts))
    assert builtin.hosts is not None
    with pytest.raises(HostsError, match="no host runs the sim"):
        place(builtin, builtin.hosts)


def test_the_security_bundle_lets_an_outside_environment_join_with_its_own_credentials(
    tmp_path: Path,
) -> None:
    """`amps security init` gives the sim's host the environment's client configuration (TLS
    with the host's certificate, the user sim.sim and its password) and the router the sim's
    access rules, bound to that host; it writes no spec file for a simulator nobody starts."""
    spec = parse_study(raw_study({"kind": "external"}, hosts=HOSTS), "study.toml")
    assert spec.hosts is not None
    bundle = init_security(spec, spec.hosts, tmp_path)
    bench = bundle.hosts["bench"]
    source = bench / "zenoh" / "sim.sim.json5"
    conf = zenoh.Config.from_file(str(source))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["connect_certificate"] == str(bench / "host.pem")
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "sim.sim"
    assert not (bench / "specs" / "sim.json").exists()
    router = json.loads(
        "\n".join(
            line
            for line in (bundle.hosts["lab"] / "zenoh" / "router.json5").read_text().splitlines()
            if not line.startswith("//")
        )
    )
    acl = router["access_control"]
    [subject] = [s for s in acl["subjects"] if s["id"] == "sim.sim"]
    assert subject["cert_common_names"] == ["bench"]
    [policy] = [p for p in acl["policies"] if p["id"] == "sim.sim"]
    rules = {r["id"]: r for r in acl["rules"]}
    sent = [rules[r] for r in policy["rules"] if rules[r]["flows"] == ["ingress"]]
    answers = [r["key_exprs"] for r in sent if "reply" in r["messages"]]
    assert answers == [[f"amps/{spec.study.id}/sim/**"]], "it answers the sim's keys only"
    tokens = [r["key_exprs"] for r in sent if "liveliness_token" in r["messages"]]
    assert tokens == [[f"amps/{spec.study.id}/alive/sim/sim"]]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    copied = copy_sim_config(source, run_dir, spec)
    assert copied == run_dir / SIM_CONFIG and copied.stat().st_mode & 0o077 == 0
    ours = zenoh.Config.from_file(str(copied))
    assert json.loads(ours.get_json("transport/auth/usrpwd/user")) == "sim.sim"
    assert json.loads(ours.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]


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


PACED = '[sim]\nkind = "external"\n[learner]\npace_s = 0.03'
"""An outside environment, and robots slow enough for it to stop mid-study (a pause after each
action: nothing of what the robots learn changes)."""


@contextlib.contextmanager
def episodes_seen(config: Path, study_id: str) -> Iterator[set[tuple[str, int]]]:
    """The (robot, episode) of every episode summary published while the block runs, seen by a
    session opened with the environment's own configuration `config` (a client of the study's
    endpoint, multicast scouting off)."""
    seen: set[tuple[str, int]] = set()

    def on_summary(sample: zenoh.Sample) -> None:
        summary = json.loads(sample.payload.to_bytes())
        seen.add((summary["robot"], int(summary["episode"])))

    conf = zenoh.Config.from_file(str(config))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        subscriber = session.declare_subscriber(f"amps/{study_id}/robot/*/episode", on_summary)
        try:
            yield seen
        finally:
            subscriber.undeclare()


def stop_and_rejoin(
    hold: contextlib.ExitStack,
    config: Path,
    study_id: str,
    folder: Path,
    said: list[str],
    total: int,
) -> subprocess.Popen[bytes]:
    """An environment joins with `config`; once a few episodes are in (not all), it is killed
    (kill -9: it says nothing) and, once the study has said it left, a new one joins: returned
    running (killed when `hold` closes if it still runs), its output in
    `folder`/second/env.out."""
    first, second = folder / "first", folder / "second"
    first.mkdir(), second.mkdir()
    with episodes_seen(config, study_id) as seen, outside_env(config, study_id, first) as env:
        wait_until(lambda: len(seen) >= 4, "the first episodes", timeout=120)
        assert len(seen) < total, "the study was over before its environment stopped"
        env.kill()
        env.wait(timeout=WAIT_S)
    wait_until(lambda: any("environment left the study" in line for line in said), "the notice")
    return hold.enter_context(outside_env(config, study_id, second))


def check_every_episode_once(run_dir: Path, episodes: int) -> None:
    """Every robot's every episode is in the results and in the store, each once."""
    rows = _episodes(run_dir)
    expected = sorted((f"{c.replace('_', '-')}-0", e) for c in CONDITIONS for e in range(episodes))
    assert sorted((r["robot"], int(r["episode"])) for r in rows) == expected
    with Store.open_readonly(run_dir / STORE_NAME) as store:
        stored = sorted((r["robot"], r["episode"]) for r in store.rows("SELECT * FROM episodes"))
    assert stored == expected


def lost_and_back(logs: Path) -> list[str]:
    """The robots whose logs say they lost the simulator and went on once it was back."""
    return sorted(
        log.name
        for log in logs.glob("learner-*.log")
        if "simulator lost" in (text := log.read_text()) and "simulator back" in text
    )


@pytest.mark.e2e
def test_robots_wait_for_an_outside_environment_that_stops_and_go_on_with_a_new_one(
    tmp_path: Path, study_id: str
) -> None:
    episodes = 8
    study = tmp_path / "outside.toml"
    study.write_text(study_text(study_id, episodes, PACED), encoding="utf-8")
    runs = tmp_path / "runs"
    args = ["run", str(study), "--runs", str(runs), "--no-progress", "--listen"]
    said: list[str] = []
    with contextlib.ExitStack() as hold:
        found = sim_config(runs, study_id)
        study_proc, _ = amps_listening(hold, lambda endpoint: [*args, endpoint], found)
        reader = threading.Thread(target=lambda: said.extend(study_proc.stdout or ()))
        reader.daemon = True  # (it ends when the study's output does)
        reader.start()
        [config] = found()
        total = len(CONDITIONS) * episodes
        env = stop_and_rejoin(hold, config, study_id, tmp_path, said, total)
        assert study_proc.wait(timeout=300) == 0, "".join(said)
        assert env.wait(timeout=WAIT_S) == 0, (tmp_path / "second" / "env.out").read_text()
        reader.join(timeout=WAIT_S)
    out = "".join(said)
    assert out.index("the outside environment left the study") < out.index(
        "the outside environment is back"
    )
    run_dir = config.parent
    check_every_episode_once(run_dir, episodes)
    assert lost_and_back(run_dir / "logs"), "a robot lost its environment mid-episode"
    assert not processes_with(study_id), "processes left behind"


def learner_logs_say(logs: Path, text: str, robots: int) -> Callable[[], bool]:
    """Whether `robots` learners' logs in `logs` say `text`."""

    def said() -> bool:
        found = [log for log in logs.glob("learner-*.log") if text in log.read_text()]
        return len(found) == robots

    return said


@pytest.mark.e2e
def test_an_outside_environment_joins_a_study_across_hosts_late_and_again_after_it_stopped(
    tmp_path: Path, study_id: str, tcp_port: int
) -> None:
    """Two hosts on loopback, TLS, passwords and access control on; the study places the sim
    on the robots' host. That host starts no simulator, writes the environment's own
    configuration (its host's certificate, the user sim.sim and its password) into its run
    folder, and its robots wait for the environment to join; it joins once they wait, is
    killed mid-study and another one joins: every episode of every robot is in, once."""
    episodes = 8
    hosts = f"""
[hosts.lab]
address = "127.0.0.1"
router = true
router_port = {tcp_port}
services = ["recorder", "teacher", "trainer"]
[hosts.bench]
address = "127.0.0.1"
services = ["sim"]
robots = ["*"]
"""
    study = tmp_path / "study.toml"
    study.write_text(study_text(study_id, episodes, PACED, hosts), encoding="utf-8")
    sec = tmp_path / "security"
    init = amps("security", "init", str(study), "--out", str(sec))
    assert init.returncode == 0, init.stdout + init.stderr
    lab_runs, bench_runs = tmp_path / "runs-lab", tmp_path / "runs-bench"
    common = ["run", str(study), "--no-progress", "--host"]
    lab_args = [*common, "lab", "--runs", str(lab_runs), "--security", str(sec / "hosts" / "lab")]
    bench_args = [*common, "bench", "--runs", str(bench_runs)]
    bench_args += ["--security", str(sec / "hosts" / "bench")]
    said: list[str] = []
    with contextlib.ExitStack() as hold:
        lab = hold.enter_context(running_amps(*lab_args))
        reader = threading.Thread(target=lambda: said.extend(lab.stdout or ()))
        reader.daemon = True  # (it ends when the lab's output does)
        reader.start()
        bench = hold.enter_context(running_amps(*bench_args))
        found = sim_config(bench_runs, study_id)
        wait_until(lambda: found() or bench.poll() is not None, "the environment's configuration")
        assert found(), bench.communicate(timeout=WAIT_S)[0]
        [config] = found()
        text = config.read_text(encoding="utf-8")
        assert f"tls/127.0.0.1:{tcp_port}" in text and '"sim.sim"' in text
        assert config.stat().st_mode & 0o077 == 0, "it holds a password: owner-only"
        logs = config.parent / "logs"
        robots = len(CONDITIONS)
        wait_until(learner_logs_say(logs, "waits for sim/sim to join", robots), "robots waiting")
        total = robots * episodes
        env = stop_and_rejoin(hold, config, study_id, tmp_path, said, total)
        bench_out, _ = bench.communicate(timeout=300)
        assert bench.returncode == 0, bench_out
        assert lab.wait(timeout=120) == 0, "".join(said)
        assert env.wait(timeout=WAIT_S) == 0, (tmp_path / "second" / "env.out").read_text()
        reader.join(timeout=WAIT_S)
    assert "an outside environment may join" in bench_out
    assert "sim-zenoh.json5" in bench_out and "examples/outside_env.py" in bench_out
    out = "".join(said)
    joined, left = out.index("the outside environment joined"), out.index("environment left")
    assert joined < left < out.index("the outside environment is back")
    assert not list(logs.glob("sim*")), "no simulator started"
    [run_dir] = list((lab_runs / study_id).iterdir())
    check_every_episode_once(run_dir, episodes)
    assert lost_and_back(logs), "a robot lost its environment mid-episode"
    assert not processes_with(study_id), "processes left behind"


def test_a_host_with_only_the_outside_environment_writes_its_configuration_and_ends(
    tmp_path: Path, study_id: str
) -> None:
    """A host the study gives nothing but the sim, which an outside program takes, starts
    nothing: it writes the environment's configuration, says how to join, and is done (it
    does not wait for a study it takes no part in)."""
    hosts = """
[hosts.lab]
address = "127.0.0.1"
router = true
services = ["recorder", "teacher", "trainer"]
robots = ["*"]
[hosts.bridge]
address = "127.0.0.2"
services = ["sim"]
"""
    study = tmp_path / "study.toml"
    study.write_text(study_text(study_id, 1, '[sim]\nkind = "external"', hosts), "utf-8")
    runs = tmp_path / "runs"
    out = amps("run", str(study), "--host", "bridge", "--insecure", "--runs", str(runs))
    said = out.stdout + out.stderr
    assert out.returncode == 0, said
    [config] = sim_config(runs, study_id)()
    conf = zenoh.Config.from_file(str(config))  # read as the environment reads it
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert "an outside environment may join" in said and "this host's part is done" in said
    assert not list((config.parent / "logs").iterdir()), "no process started"
