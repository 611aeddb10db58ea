"""A study taught by an outside program (`[teacher] kind = "external"`): `amps run --listen`
starts everything but the teacher, writes the teacher's Zenoh configuration, and waits; the
example teacher (examples/outside_teacher.py: zenoh and the standard library only) joins with
it, and every label it sends is the study's, once."""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import socket
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from amps.cli import listen_endpoint
from amps.launcher import TEACHER_CONFIG, Launcher, write_teacher_config
from schemas.study import parse_study
from services.recorder.store import STORE_NAME, Store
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

EXAMPLE = ROOT / "examples" / "outside_teacher.py"


def external_study(path: Path, study_id: str, episodes: int = 3, hosts: str = "") -> Path:
    """A study an outside teacher named "outside" teaches: a policy-shaping robot (a query
    every action) and an Active AMPS robot (attention requests, then queries)."""
    path.write_text(
        f"""
[study]
id = "{study_id}"
episodes = {episodes}
[teacher]
kind = "external"
name = "outside"
[[robots]]
condition = "policy_shaping"
[[robots]]
condition = "active_amps"
{hosts}""",
        encoding="utf-8",
    )
    return path


@pytest.fixture
def study_id() -> Iterator[str]:
    yield from own_study_id("ext")


def test_external_is_a_teacher_kind_in_wall_clock_time_with_no_teacher_process() -> None:
    raw = {
        "study": {"id": "s"},
        "teacher": {"kind": "external", "name": "outside"},
        "robots": [{"condition": "policy_shaping"}],
    }
    spec = parse_study(raw)
    assert spec.teacher is not None and spec.teacher.kind == "external"
    assert not spec.repeatable  # time is the wall clock's, as with a person
    assert [r.teacher for r in spec.robot_runs()] == ["outside"]
    plan = Launcher(spec, None, Path("unused")).local_plan("tcp/127.0.0.1:7450")
    assert [role for _, role, _, _ in plan] == ["recorder", "sim", "robot"]


def test_the_teacher_configuration_is_a_loopback_client_zenoh_reads(tmp_path: Path) -> None:
    spec = parse_study(
        {
            "study": {"id": "s"},
            "teacher": {"kind": "external", "name": "outside"},
            "robots": [{"condition": "policy_shaping"}],
        }
    )
    path = write_teacher_config(tmp_path, spec, "tcp/127.0.0.1:7450")
    assert path == tmp_path / TEACHER_CONFIG
    conf = zenoh.Config.from_file(str(path))  # read as the teacher reads it; no session opened
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7450"]
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


NOT_ENDPOINTS = ["bogus", "127.0.0.1:7450", "tls/127.0.0.1:7450", "tcp/127.0.0.1:0"]
NOT_ENDPOINTS += ["tcp/127.0.0.1:70000", "tcp/127.0.0.1", "tcp/0.0.0.0:7450", "tcp/[::]:7450"]
NOT_ENDPOINTS += ["tcp/127.0.0.1:7450#iface=lo"]


@pytest.mark.parametrize("text", NOT_ENDPOINTS)
def test_listen_refuses_what_is_not_a_tcp_endpoint_with_a_port(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        listen_endpoint(text)


def test_listen_takes_addresses_and_names() -> None:
    for text in ("tcp/127.0.0.1:7450", "tcp/[::1]:7450", "tcp/localhost:7450"):
        assert listen_endpoint(text) == text


def test_a_malformed_endpoint_or_a_port_in_use_is_an_error_not_a_traceback(
    tmp_path: Path,
) -> None:
    study = external_study(tmp_path / "study.toml", "ext-refused")
    runs = tmp_path / "runs"
    bad = amps("run", str(study), "--listen", "127.0.0.1:7450", "--runs", str(runs))
    assert bad.returncode == 2
    assert "give tcp/HOST:PORT" in bad.stderr and "Traceback" not in bad.stderr
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        busy = amps("run", str(study), "--listen", f"tcp/127.0.0.1:{port}", "--runs", str(runs))
    assert busy.returncode == 1, busy.stdout + busy.stderr
    assert "port is in use" in busy.stdout
    assert "Traceback" not in busy.stdout + busy.stderr
    assert not runs.exists(), "nothing starts before the endpoint is known to be free"


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as f:
        return list(csv.DictReader(f))


def teacher_configs(runs: Path, study_id: str) -> Callable[[], list[Path]]:
    """The teacher's Zenoh configurations `amps run` has written into `runs` so far."""
    return lambda: list(runs.glob(f"{study_id}/*/{TEACHER_CONFIG}"))


def wait_config(runs: Path, study_id: str, proc: subprocess.Popen[str]) -> Path:
    """The teacher's Zenoh configuration `amps run` writes into its run folder, waited for."""
    found: list[Path] = []

    def written() -> bool:
        found[:] = teacher_configs(runs, study_id)()
        return bool(found) or proc.poll() is not None

    wait_until(written, f"the teacher's Zenoh configuration in {runs}")
    assert found, proc.communicate(timeout=WAIT_S)[0]
    return found[0]


@contextlib.contextmanager
def outside_teacher(config: Path, study_id: str, folder: Path) -> Iterator[subprocess.Popen[bytes]]:
    """The example teacher, joining with `config` (its output in `folder`/teacher.out, the
    labels it sent in `folder`/sent.jsonl); killed by its pid if it still runs when the block
    ends, also when the test fails."""
    flags = ["--study", study_id, "--name", "outside", "--log", str(folder / "sent.jsonl")]
    with running_example(EXAMPLE, ["--config", str(config), *flags], folder / "teacher.out") as p:
        yield p


def check_sent_labels_recorded(run_dir: Path, folder: Path, episodes: int) -> None:
    """Both robots ran every episode; the labels the teacher sent are those of labels.csv, of
    the store and of the robots' counts, each exactly once; the teacher granted requests."""
    said = (folder / "teacher.out").read_text()
    rows = _csv(run_dir / "episodes.csv")
    assert sorted((r["robot"], int(r["episode"])) for r in rows) == [
        (robot, e) for robot in ("active-amps-0", "policy-shaping-0") for e in range(episodes)
    ]
    lines = (folder / "sent.jsonl").read_text(encoding="utf-8").splitlines()
    sent = [json.loads(line) for line in lines]
    assert sent, said
    assert all(lab["teacher"] == "outside" and lab["label"] == 1 for lab in sent)

    def rows_of(labels: list[dict[str, object]]) -> list[tuple[str, ...]]:
        fields = ("label_id", "query_id", "robot", "state", "action", "label")
        return sorted(tuple(str(lab[f]) for f in fields) for lab in labels)

    recorded = _csv(run_dir / "labels.csv")
    assert rows_of(list(recorded)) == rows_of(sent)  # each label sent, once, and no other
    with Store.open_readonly(run_dir / STORE_NAME) as store:
        stored = [dict(r) for r in store.rows("SELECT * FROM labels")]
        granted = list(store.rows("SELECT * FROM requests WHERE teacher = 'outside'"))
    assert rows_of(stored) == rows_of(sent)
    counted = sum(int(r["labels_positive"]) + int(r["labels_negative"]) for r in rows)
    assert counted == len(sent), "the robots took each label once"
    assert granted, "the Active AMPS robot's attention requests were granted"
    assert f"{len(sent)} labels sent" in said


@pytest.mark.e2e
def test_an_outside_teacher_teaches_a_study_and_each_label_it_sent_is_recorded_once(
    tmp_path: Path, study_id: str
) -> None:
    episodes = 3
    study = external_study(tmp_path / "study.toml", study_id, episodes)
    runs = tmp_path / "runs"
    args = ["run", str(study), "--runs", str(runs), "--no-progress", "--listen"]
    with contextlib.ExitStack() as hold:
        configs = teacher_configs(runs, study_id)
        study_proc, endpoint = amps_listening(hold, lambda at: [*args, at], configs)
        [config] = configs()
        with outside_teacher(config, study_id, tmp_path) as teacher:
            out, _ = study_proc.communicate(timeout=240)
            assert study_proc.returncode == 0, out
            # the study over, the launcher's token goes and the teacher ends by itself
            assert teacher.wait(timeout=WAIT_S) == 0, (tmp_path / "teacher.out").read_text()
    assert f"listens on {endpoint}" in out
    assert "the teacher outside joined" in out
    check_sent_labels_recorded(config.parent, tmp_path, episodes)
    assert not processes_with(study_id), "processes left behind"


@pytest.mark.e2e
def test_an_outside_teacher_joins_a_study_across_hosts_with_its_tls_credentials(
    tmp_path: Path, study_id: str, tcp_port: int
) -> None:
    """Two hosts on loopback, TLS, passwords and access control on: the host the study places
    the teacher on starts no teacher and writes the teacher's own configuration (its
    certificate, user and password) into its run folder; the example joins with it."""
    episodes = 3
    hosts = f"""
[hosts.lab]
address = "127.0.0.1"
router = true
router_port = {tcp_port}
services = ["teacher", "sim", "recorder", "trainer"]
[hosts.robots]
address = "127.0.0.1"
robots = ["*"]
"""
    study = external_study(tmp_path / "study.toml", study_id, episodes, hosts)
    sec = tmp_path / "security"
    init = amps("security", "init", str(study), "--out", str(sec))
    assert init.returncode == 0, init.stdout + init.stderr
    lab_runs, robot_runs = tmp_path / "runs-lab", tmp_path / "runs-robots"
    lab_args = ["run", str(study), "--host", "lab", "--runs", str(lab_runs), "--no-progress"]
    robot_args = ["run", str(study), "--host", "robots", "--runs", str(robot_runs), "--no-progress"]
    with running_amps(*lab_args, "--security", str(sec / "hosts" / "lab")) as lab:
        config = wait_config(lab_runs, study_id, lab)
        text = config.read_text(encoding="utf-8")
        assert "tls/127.0.0.1" in text and "teacher.outside" in text
        assert config.stat().st_mode & 0o077 == 0, "it holds a password: owner-only"
        with (
            outside_teacher(config, study_id, tmp_path) as teacher,
            running_amps(*robot_args, "--security", str(sec / "hosts" / "robots")) as robots,
        ):
            robots_out, _ = robots.communicate(timeout=240)
            assert robots.returncode == 0, robots_out
            lab_out, _ = lab.communicate(timeout=120)
            assert lab.returncode == 0, lab_out
            assert teacher.wait(timeout=WAIT_S) == 0, (tmp_path / "teacher.out").read_text()
    [run_dir] = list((lab_runs / study_id).iterdir())
    assert not list((run_dir / "logs").glob("oracle*")), "no teacher started on its host"
    check_sent_labels_recorded(run_dir, tmp_path, episodes)
    assert not processes_with(study_id), "processes left behind"


@pytest.mark.e2e
def test_the_study_says_when_its_outside_teacher_leaves_and_when_it_is_back(
    tmp_path: Path, study_id: str
) -> None:
    study = external_study(tmp_path / "study.toml", study_id, episodes=6)
    runs = tmp_path / "runs"
    args = ["run", str(study), "--runs", str(runs), "--no-progress", "--listen"]
    said: list[str] = []
    with contextlib.ExitStack() as hold:
        configs = teacher_configs(runs, study_id)
        study_proc, _ = amps_listening(hold, lambda at: [*args, at], configs)
        assert study_proc.stdout is not None
        reader = threading.Thread(target=lambda: said.extend(study_proc.stdout or ()))
        reader.start()
        [config] = configs()
        first, second = tmp_path / "first", tmp_path / "second"
        first.mkdir(), second.mkdir()
        with outside_teacher(config, study_id, first) as teacher:
            sent = first / "sent.jsonl"
            wait_until(lambda: sent.exists() and sent.read_text().count("\n") >= 5, "labels")
            teacher.kill()
            teacher.wait(timeout=WAIT_S)
        wait_until(lambda: any("left the study" in line for line in said), "the notice")
        with outside_teacher(config, study_id, second) as teacher:
            assert study_proc.wait(timeout=240) == 0, "".join(said)
            assert teacher.wait(timeout=WAIT_S) == 0, (second / "teacher.out").read_text()
        reader.join(timeout=WAIT_S)
    out = "".join(said)
    assert "the outside teacher outside left the study" in out
    assert "the outside teacher outside is back" in out
    assert out.index("left the study") < out.index("is back")
    assert not processes_with(study_id), "processes left behind"
