"""Fault injection: signals to the launcher, stray runs, a flooding process, realtime step checks, damaged
bags x every packcool-bag command, bad options and parameters (one `error:` line each), --help of the nodes."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from packcool_msgs.msg import CoolingCommand, EpisodeSummary, PackState
from rclpy.duration import Duration
from ros_util import REPO, node_command, spin_until
from test_bag import write_bag

from packcool_bag.cli import main as bag_main
from packcool_bag.reader import read_episodes
from packcool_bag.recover import recover
from packcool_controller.checkpoint import PRETRAINED_DIR
from packcool_controller.classical import PIPolicy
from packcool_controller.evaluate import evaluate_policy
from packcool_ros.ros_common import COMMAND_SUBSCRIPTION_QOS, DIAGNOSTICS_QOS, EPISODE_QOS, STATE_QOS
from packcool_sim.plant import PlantParameters, sample_coefficients

FLOOD_RATE = 6000.0      # commands per second asked of the flooding process
MIN_FLOOD_RATE = 5000.0  # what it must reach for the test to count
EPISODES = 5             # of the flooded lockstep run: long enough to outlast the flood
MALFORMED_COMMAND = b"\x00\x01\x00\x00" + b"\xff" * 20   # CDR header, then a frame_id longer than the message


def one_error_line(result: subprocess.CompletedProcess) -> str:
    """The single stderr line of a refused command, checked to be one `error:` line and no traceback."""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.stdout + result.stderr
    return lines[0]


def children(pid: int) -> list[int]:
    """Direct children of ``pid``, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError):
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    """Running (a zombie waiting for init to reap it counts as gone)."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_until(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)         # polling a process table, not standing in for a message
    return condition()


# ---------------------------------------------------------------------------------------------- point 1
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGKILL],
                         ids=["SIGINT", "SIGTERM", "SIGHUP", "SIGKILL"])
def test_launcher_signals_leave_no_node_and_keep_the_record(ros_node, tmp_path, sig):
    namespace = f"/sig{sig.value}"
    states: list[PackState] = []
    subscription = ros_node.create_subscription(PackState, f"{namespace}/state", states.append, STATE_QOS)
    launcher = subprocess.Popen([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "100",
                                 "--namespace", namespace, "--out", str(tmp_path)], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert spin_until(ros_node, lambda: any(s.step >= 50 for s in states), 120), "the run never started"
        nodes = children(launcher.pid)
        assert len(nodes) == 3
        launcher.send_signal(sig)
        out, err = launcher.communicate(timeout=90)
    finally:
        ros_node.destroy_subscription(subscription)
        if launcher.poll() is None:
            launcher.kill()
    assert wait_until(lambda: not any(alive(pid) for pid in nodes), 30), "a node outlived the launcher"
    (run_dir,) = tmp_path.iterdir()
    assert (run_dir / "bag" / "metadata.yaml").exists()           # finalised, even after a SIGKILL
    assert "Traceback" not in err
    if sig == signal.SIGKILL:
        assert launcher.returncode == -signal.SIGKILL
        return
    assert launcher.returncode == 128 + sig.value
    summary = json.loads((run_dir / "summary.json").read_text())
    assert all(e["steps"] == 1000 for e in summary["episodes"])


def test_a_run_never_reports_another_runs_episodes(ros_node, tmp_path):
    """30 latched summaries of an orphaned sim on the same namespace: the new run reports only its own."""
    namespace = "/stray"
    publisher = ros_node.create_publisher(EpisodeSummary, f"{namespace}/episode", EPISODE_QOS)
    for episode in range(30):
        publisher.publish(EpisodeSummary(episode=episode, steps=1000, cumulative_reward=-1.0, run_id="orphan"))
    result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "1", "--no-record",
                             "--namespace", namespace, "--out", str(tmp_path), "--timeout", "600"], cwd=REPO,
                            capture_output=True, text=True, timeout=660)
    ros_node.destroy_publisher(publisher)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("episode ") == 1
    (run_dir,) = tmp_path.iterdir()
    (episode,) = json.loads((run_dir / "summary.json").read_text())["episodes"]
    assert episode["steps"] == 1000 and episode["cumulative_reward"] != -1.0
    assert len(episode["controllers"]) == 1 and episode["controllers"][0].endswith("(pi)")


# ---------------------------------------------------------------------------------------------- point 3
def test_a_flood_changes_nothing_and_is_counted_exactly(ros_node, processes, tmp_path):
    """Stale-step and invalid commands at >= 5k/s from another process joining a lockstep PI run."""
    namespace = "/flood"
    summaries: list[EpisodeSummary] = []
    states: list[PackState] = []
    diagnostics: list[dict[str, str]] = []

    def on_diagnostics(message: DiagnosticArray) -> None:
        diagnostics.extend({kv.key: kv.value for kv in s.values}
                           for s in message.status if s.name == f"{namespace}/sim")

    subscriptions = [ros_node.create_subscription(EpisodeSummary, f"{namespace}/episode", summaries.append,
                                                  EPISODE_QOS),
                     ros_node.create_subscription(PackState, f"{namespace}/state", states.append, STATE_QOS),
                     ros_node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, DIAGNOSTICS_QOS)]
    bag = tmp_path / "bag"
    processes.start("recorder", node_command("packcool_bag.recorder_node", namespace, f"bag_path:={bag}"))
    processes.start("controller", node_command("packcool_controller.controller_node", namespace, "policy:=pi",
                                               node_file="controller.yaml"))
    flooder = subprocess.Popen([sys.executable, str(Path(__file__).with_name("ros_flood.py")), namespace,
                                str(FLOOD_RATE), "2.0", "2"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert flooder.stdout.readline().strip() == "READY"
        processes.start("sim", node_command("packcool_sim.sim_node", namespace, f"episodes:={EPISODES}", "seed:=3",
                                            "wait_for_subscribers:=3", node_file="sim.yaml"))
        assert spin_until(ros_node, lambda: any(s.step >= 1 for s in states), 120)
        flooder.stdin.write("go\n")       # it joins the running system: its publisher appears now
        flooder.stdin.flush()
        report_line = []
        while flooder.poll() is None or not report_line:      # spin (the sim keeps publishing) until the report
            rclpy.spin_once(ros_node, timeout_sec=0.05)
            if flooder.poll() is not None:
                report_line = flooder.stdout.read().strip().splitlines()
        report = json.loads(report_line[-1])
    finally:
        if flooder.poll() is None:
            flooder.kill()
    rate = report["sent"] / report["seconds"]
    print(f"flood: {report['sent']} commands in {report['seconds']:.2f} s = {rate:.0f}/s")
    assert report["acknowledged"] and rate >= MIN_FLOOD_RATE
    assert spin_until(ros_node, lambda: len(summaries) >= EPISODES, 240)
    assert spin_until(ros_node, lambda: diagnostics and int(diagnostics[-1]["rejected_commands"]) >= report["sent"], 20)
    assert int(diagnostics[-1]["rejected_commands"]) == report["sent"]          # exact
    params = PlantParameters()
    coefficients = np.stack([sample_coefficients(np.random.default_rng(3 + k), params) for k in range(EPISODES)])
    expected = evaluate_policy(PIPolicy(params.dt), coefficients, params).per_ic
    assert [s.cumulative_reward for s in summaries] == pytest.approx(expected.tolist(), rel=1e-9)
    assert all(s.fail_safe_steps == 0 for s in summaries)
    assert sum(s.rejected_commands for s in summaries) <= report["sent"]
    processes.stop("recorder")
    for subscription in subscriptions:
        ros_node.destroy_subscription(subscription)
    from rosbags.highlevel import AnyReader

    from packcool_bag.typestore import packcool_typestore

    controller, flood = [], 0
    with AnyReader([bag], default_typestore=packcool_typestore()) as reader:
        commands = [c for c in reader.connections if c.topic == f"{namespace}/cooling_command"]
        for connection, _, raw in reader.messages(connections=commands):
            message = reader.deserialize(raw, connection.msgtype)
            if message.controller_id == "flooder":
                flood += 1
            else:
                controller.append((message.episode, message.step, message.sigma))
    # every command of the controller, with no gap: the flood pushed none out. A state the sim re-sent while
    # its answer waited behind the flood gets that answer again (same step and sigma): drop such repeats.
    # Commands sent before the recorder's subscription matched the controller's publisher are the start-up
    # race of docs/system.md (seen only at load average 12-14 on 2 cores: the first 1 and 24), not the flood's.
    answers = [command for index, command in enumerate(controller) if index == 0 or command != controller[index - 1]]
    expected_commands = [(e, s) for e in range(EPISODES) for s in range(1000)]
    lost_at_start = len(expected_commands) - len(answers)
    print(f"recorder: {len(answers)} controller answers (+{len(controller) - len(answers)} re-sent), "
          f"{lost_at_start} sent before it matched")
    assert [(episode, step) for episode, step, _ in answers] == expected_commands[lost_at_start:]
    assert flood == report["sent"]


def test_a_controller_restarted_mid_run_leaves_no_gap_in_the_bag(ros_node, processes, tmp_path):
    """kill -9 of the controller in a lockstep run, then a new one with run_system's parameters
    (wait_for_command_nodes:=recorder,sim): every step it commanded is in the bag."""
    namespace = "/restart"
    states: list[PackState] = []
    subscription = ros_node.create_subscription(PackState, f"{namespace}/state", states.append, STATE_QOS)
    bag = tmp_path / "bag"
    controller = ("packcool_controller.controller_node", namespace, "policy:=pi",
                  "wait_for_command_nodes:=recorder,sim")
    processes.start("recorder", node_command("packcool_bag.recorder_node", namespace, f"bag_path:={bag}"))
    processes.start("sim", node_command("packcool_sim.sim_node", namespace, "episodes:=20", "seed:=5",
                                        "wait_for_subscribers:=3", node_file="sim.yaml"))
    processes.start("controller", node_command(*controller, node_file="controller.yaml"))
    assert spin_until(ros_node, lambda: len(states) > 300, 120)
    processes.stop("controller", signal.SIGKILL)
    assert spin_until(ros_node, lambda: any(state.fail_safe for state in states[-5:]), 30)   # the sim is on its own
    restarted = processes.start("controller", node_command(*controller, node_file="controller.yaml"))
    restart_index = len(states)
    assert spin_until(ros_node, lambda: sum(not s.fail_safe for s in states[restart_index:]) > 500, 120)
    processes.stop("sim")              # the flow ends first: the recorder then has every command in flight
    processes.stop("recorder")
    ros_node.destroy_subscription(subscription)
    from rosbags.highlevel import AnyReader

    from packcool_bag.typestore import packcool_typestore

    commanded, recorded_states = set(), []
    with AnyReader([bag], default_typestore=packcool_typestore()) as reader:
        for connection, _, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            if connection.topic == f"{namespace}/cooling_command" and message.controller_id.endswith(
                    f"pid {restarted.pid}"):
                commanded.add((message.episode, message.step))
            elif connection.topic == f"{namespace}/state":
                recorded_states.append((message.episode, message.step, message.fail_safe))
    first_fail_safe = next(index for index, state in enumerate(recorded_states)
                           if state[2] and index > 300)
    applied = [(episode, step - 1) for episode, step, fail_safe in recorded_states[first_fail_safe:]
               if step > 0 and not fail_safe]            # a state's sigma is the answer to the state before it
    print(f"restart: {len(applied)} steps commanded by the new controller, {len(commanded)} of its commands in the bag")
    assert len(applied) >= 400
    missing = [key for key in applied if key not in commanded]
    assert not missing, f"{len(missing)} commands of the restarted controller are not in the bag, first {missing[:3]}"


def test_the_sim_waits_for_its_named_listeners_not_for_a_count(ros_node, processes, tmp_path):
    """Two subscriptions of another process on the state topic and a command publisher do not start a sim
    told to wait for the recorder by name (a count of 2 would have): its first state comes once the recorder
    listens, and the bag holds the episode from step 0."""
    namespace = "/named"
    states: list[PackState] = []
    for _ in range(2):
        ros_node.create_subscription(PackState, f"{namespace}/state", states.append, STATE_QOS)
    ros_node.create_publisher(CoolingCommand, f"{namespace}/cooling_command", COMMAND_SUBSCRIPTION_QOS)
    processes.start("sim", node_command("packcool_sim.sim_node", namespace, "episodes:=1", "wait_for_nodes:=recorder",
                                        "startup_grace:=300.0", node_file="sim.yaml"))
    assert not spin_until(ros_node, lambda: states, 8.0), "the sim started before the recorder listened"
    bag = tmp_path / "bag"
    processes.start("recorder", node_command("packcool_bag.recorder_node", namespace, f"bag_path:={bag}"))
    assert spin_until(ros_node, lambda: states, 120)
    assert (states[0].episode, states[0].step) == (0, 0)
    processes.stop("sim")
    processes.stop("recorder")
    from rosbags.highlevel import AnyReader

    from packcool_bag.typestore import packcool_typestore

    with AnyReader([bag], default_typestore=packcool_typestore()) as reader:
        recorded = [reader.deserialize(raw, connection.msgtype) for connection, _, raw in reader.messages()
                    if connection.topic == f"{namespace}/state"]
    assert recorded and (recorded[0].episode, recorded[0].step) == (0, 0)


# ---------------------------------------------------------------------------------------------- point 2
def test_realtime_applies_only_commands_for_the_current_state_from_its_controller(ros_node, processes):
    """Wrong episode, future, old and second-sender commands, and bytes that are no command, in realtime:
    none changes a step, each is counted as rejected."""
    namespace = "/rtcheck"
    intruder = ros_node.create_publisher(CoolingCommand, f"{namespace}/cooling_command", COMMAND_SUBSCRIPTION_QOS)
    sent = [0]
    states: list[PackState] = []
    diagnostics: list[dict[str, str]] = []

    def on_state(message: PackState) -> None:
        states.append(message)
        if message.terminated or message.truncated or message.step < 20:
            return
        for episode, step, controller_id in ((message.episode + 1, message.step, "/rtcheck/controller"),
                                             (message.episode, message.step + 3, "/rtcheck/controller"),
                                             (message.episode, message.step - 15, "/rtcheck/controller"),
                                             (message.episode, message.step, "intruder")):
            intruder.publish(CoolingCommand(episode=episode, step=step, sigma=1.0, policy="x",
                                            controller_id=controller_id))
            sent[0] += 1
        intruder.publish(MALFORMED_COMMAND)      # raw bytes typed CoolingCommand that are not one
        sent[0] += 1

    def on_diagnostics(message: DiagnosticArray) -> None:
        diagnostics.extend({kv.key: kv.value for kv in s.values}
                           for s in message.status if s.name == f"{namespace}/sim")

    subscriptions = [ros_node.create_subscription(PackState, f"{namespace}/state", on_state, STATE_QOS),
                     ros_node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, DIAGNOSTICS_QOS)]
    processes.start("controller", node_command("packcool_controller.controller_node", namespace, "policy:=constant",
                                               "constant_sigma:=0.25"))
    processes.start("sim", node_command("packcool_sim.sim_node", namespace, "mode:=realtime", "rate:=100.0",
                                        "episodes:=1", "plant.episode_steps:=300", "wait_for_subscribers:=2",
                                        node_file="sim.yaml"))
    assert spin_until(ros_node, lambda: any(s.truncated or s.terminated for s in states), 120)
    assert intruder.wait_for_all_acked(Duration(seconds=30))
    assert spin_until(ros_node, lambda: diagnostics and int(diagnostics[-1]["rejected_commands"]) >= sent[0], 20)
    for subscription in subscriptions:
        ros_node.destroy_subscription(subscription)
    ros_node.destroy_publisher(intruder)
    # every stray command refused (the controller's own may be too, if later than max_command_lag steps)
    assert sent[0] > 500 and int(diagnostics[-1]["rejected_commands"]) >= sent[0]
    applied = [s.sigma for s in states if s.step > 0 and not s.fail_safe]
    assert len(applied) > 250 and set(applied) == {0.25}                        # sigma 1.0 never applied


# ---------------------------------------------------------------------------------------------- point 4
@pytest.fixture(scope="module")
def bad_bags(tmp_path_factory) -> dict[str, Path]:
    """A good bag, its .mcap cut at 10/50/90 % next to the intact metadata.yaml, an empty and a random .mcap."""
    folder = tmp_path_factory.mktemp("bags")
    write_bag(folder / "good", episodes=10, steps=300, retransmit=False)    # chunks of 100: 30 in the file
    (mcap,) = (folder / "good").glob("*.mcap")
    data = mcap.read_bytes()
    bags = {}
    for percent in (10, 50, 90):
        bag = folder / f"cut{percent}"
        bag.mkdir()
        (bag / mcap.name).write_bytes(data[: len(data) * percent // 100])
        shutil.copy(folder / "good" / "metadata.yaml", bag)
        bags[bag.name] = bag
    (folder / "empty.mcap").write_bytes(b"")
    (folder / "random.mcap").write_bytes(np.random.default_rng(0).bytes(50_000))
    return bags | {"empty": folder / "empty.mcap", "random": folder / "random.mcap", "good": folder / "good"}


COMMANDS = {"info": lambda bag, out: ["info", str(bag)], "summary": lambda bag, out: ["summary", str(bag)],
            "plot": lambda bag, out: ["plot", str(bag), "--out", str(out / "plots")],
            "export": lambda bag, out: ["export", str(bag), str(out / "table.csv")],
            "compare": lambda bag, out: ["compare", str(out.parent / "good"), str(bag), "--out", str(out / "c.png")],
            "play": lambda bag, out: ["play", str(bag), "--wait", "0"]}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("kind", ["cut10", "cut50", "cut90", "empty", "random"])
def test_every_bag_command_refuses_a_damaged_file_with_one_line(bad_bags, tmp_path, command, kind):
    bag = bad_bags[kind]
    out = bad_bags["good"].parent / f"out_{command}_{kind}"
    out.mkdir()
    errors, output = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(errors), contextlib.redirect_stdout(output):
        code = bag_main(COMMANDS[command](bag, out))
    lines = errors.getvalue().strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("error:") and str(bag) in lines[0]


def test_damaged_file_refused_by_the_command_itself_without_a_traceback(bad_bags):
    result = subprocess.run([sys.executable, "-m", "packcool_bag", "summary", str(bad_bags["cut50"])],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "recover" in one_error_line(result)


@pytest.mark.parametrize("kind", ["cut10", "cut50", "cut90"])
def test_recover_salvages_the_truncated_bags(bad_bags, tmp_path, kind):
    result = recover(bad_bags[kind], tmp_path / "recovered")
    episodes = list(read_episodes(tmp_path / "recovered"))
    assert result.messages > 0 and sum(e.steps + 1 for e in episodes) == result.messages
    assert [e.step[0] for e in episodes] == [0] * len(episodes)
    assert all(not e.partial for e in episodes[:-1])          # only the episode at the cut can be partial


# ---------------------------------------------------------------------------------------------- points 6, 7, 9
def run_system(*arguments: str, python: str = sys.executable, script: Path = REPO / "run_system.py",
               timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([python, str(script), *arguments], cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("arguments,expected", [
    (["--rate", "0"], "--rate"), (["--timeout", "-1"], "--timeout"), (["--namespace", "bad//ns"], "namespace"),
    (["--real-time-factor", "0"], "--real-time-factor"), (["--train", "ppo", "--train-steps", "0"], "--train-steps"),
    (["--episodes", "0"], "--episodes"), (["--policy", "nope"], "--policy"),
    (["--config", str(REPO / "config" / "plant.yaml")], "not a folder"), (["--kp", "nan"], "kp"),
    (["--live", "BUSY"], "in use")])
def test_run_system_refuses_bad_options_with_one_line(arguments, expected):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:       # a port another server holds
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        arguments = [str(busy.getsockname()[1]) if item == "BUSY" else item for item in arguments]
        result = run_system(*arguments)
    assert result.returncode == 2 and expected in one_error_line(result)


@pytest.mark.parametrize("policy,contents,expected", [
    ("hjbppo", b"not a checkpoint", "not a readable checkpoint"), ("pi", None, "--policy pi takes none")])
def test_run_system_refuses_a_bad_checkpoint_in_one_line_before_any_node_starts(tmp_path, policy, contents, expected):
    """A corrupt checkpoint, or one given to a classical policy (which would ignore it): exit 2, one line,
    and no run folder (the check comes before the nodes and the bag)."""
    checkpoint = tmp_path / "given.pt"
    checkpoint.write_bytes(contents) if contents is not None else shutil.copy(PRETRAINED_DIR / "hjbppo.pt", checkpoint)
    runs = tmp_path / "runs"
    result = run_system("--policy", policy, "--checkpoint", str(checkpoint), "--no-record", "--out", str(runs))
    assert result.returncode == 2 and expected in one_error_line(result)
    assert not runs.exists() or not any(runs.iterdir())


def test_run_system_works_with_any_python3_and_says_what_to_run_without_set_up(tmp_path):
    system_python = shutil.which("python3", path="/usr/bin:/usr/local/bin:/bin")
    assert system_python is not None
    config = tmp_path / "config"
    config.mkdir()
    (config / "plant.yaml").write_text("/**:\n  ros__parameters:\n    plant:\n      nx: 101\n      dt: 0.5\n")
    result = run_system("--config", str(config), python=system_python)     # needs packcool_sim.config: the venv's
    assert result.returncode == 2 and "sigma dt / dx" in one_error_line(result)
    shutil.copy(REPO / "run_system.py", tmp_path / "run_system.py")
    result = run_system(python=system_python, script=tmp_path / "run_system.py")
    assert result.returncode == 2 and "make setup" in one_error_line(result)


@pytest.mark.parametrize("parameters", [["-p", "plant.nx:=abc"], ["-p", "fail_safe_sigma:=3.0"], ["-p", "mode:=fast"],
                                        ["--params-file", "MALFORMED"]])
@pytest.mark.ros
def test_a_node_refuses_bad_parameters_with_one_line(tmp_path, parameters):
    malformed = tmp_path / "malformed.yaml"
    malformed.write_text("/**:\n  ros__parameters:\n    plant: [1, 2\n")
    parameters = [str(malformed) if item == "MALFORMED" else item for item in parameters]
    result = subprocess.run([sys.executable, "-m", "packcool_sim.sim_node", "--ros-args", "-r", "__ns:=/badparams",
                             "--params-file", str(REPO / "config" / "plant.yaml"), *parameters],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert result.returncode == 2
    one_error_line(result)


@pytest.mark.parametrize("namespaces", ["['/abs']", "['sim 0']", "['a//b']", "['ok', '9x']", "['a', 'a']"])
@pytest.mark.ros
def test_the_recorder_refuses_namespaces_that_are_no_relative_names_and_creates_no_bag(tmp_path, namespaces):
    result = subprocess.run([sys.executable, "-m", "packcool_bag.recorder_node", "--ros-args", "-r", "__ns:=/badns",
                             "-p", f"bag_path:={tmp_path / 'bag'}", "-p", f"namespaces:={namespaces}"],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert result.returncode == 2 and "namespaces" in one_error_line(result)
    assert not (tmp_path / "bag").exists()


@pytest.mark.parametrize("namespaces", ["['/abs']", "['sim 0']", "['a', 'a']", "[]", "file: []"])
@pytest.mark.ros
def test_a_sim_process_refuses_plant_namespaces_that_are_no_relative_names(tmp_path, namespaces):
    """On the command line, or in a parameter file ("file: ..."; an empty YAML list reaches the node as None)."""
    given = ["-p", f"namespaces:={namespaces}"]
    if namespaces.startswith("file: "):
        (tmp_path / "sims.yaml").write_text(f"/**:\n  ros__parameters:\n    namespaces: {namespaces[6:]}\n")
        given = ["--params-file", str(tmp_path / "sims.yaml")]
    result = subprocess.run([sys.executable, "-m", "packcool_sim.sim_node", "--ros-args", "-r", "__ns:=/badns",
                             "--params-file", str(REPO / "config" / "plant.yaml"), *given],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    line = one_error_line(result)
    assert result.returncode == 2 and "namespaces" in line and "None" not in line


# ---------------------------------------------------------------------------------------------- --help
NODE_MODULES = {"packcool-sim": "packcool_sim.sim_node", "packcool-controller": "packcool_controller.controller_node",
                "packcool-trainer": "packcool_trainer.trainer_node", "packcool-recorder": "packcool_bag.recorder_node"}


def help_invocations(command: str) -> list[list[str]]:
    return [[str(Path(sys.executable).with_name(command)), "--help"], [sys.executable, "-m", NODE_MODULES[command], "-h"]]


@pytest.fixture(scope="module")
def node_help(help_output):
    """help_output with all eight node help launches started (two at a time) at the first help test."""
    help_output.prefetch(invocation for node in NODE_MODULES for invocation in help_invocations(node))
    yield help_output
    help_output.drain()


@pytest.mark.parametrize("command,parameter", [("packcool-sim", "fail_safe_sigma"), ("packcool-controller", "policy"),
                                               ("packcool-trainer", "algorithm"), ("packcool-recorder", "bag_path")])
def test_every_node_command_prints_help_and_starts_nothing(node_help, command, parameter):
    """Both ways in (the console command's --help, python -m's -h), each a process in an empty folder of its own
    (the --help launches are shared with tests/test_help.py)."""
    for invocation in help_invocations(command):
        result, folder = node_help(*invocation)
        assert result.returncode == 0 and result.stderr == "", result.stderr
        assert result.stdout.startswith(("Simulator", "Controller", "Trainer", "Recorder"))
        assert "Parameters" in result.stdout and f"  {parameter} = " in result.stdout
        assert ("plant.nx = 101" in result.stdout) == (command != "packcool-recorder")
        assert list(folder.iterdir()) == []                  # no bag, no runs folder, nothing written


@pytest.mark.ros
def test_a_node_drops_errors_of_rclpy_finalisers_after_a_stop_signal_only(monkeypatch, capsys):
    """A stop signal's KeyboardInterrupt can land inside rclpy's construction of an object (an executor Task left
    without ``_exception``: its ``__del__`` then fails, "Exception ignored in ... Traceback" in a controller's log on
    a clean stop). The nodes' unraisable hook drops an rclpy finaliser's error after a stop signal; before one,
    and for anything not rclpy's, Python's own hook reports it."""
    from packcool_ros import ros_common

    class HalfBuilt:                     # stands for rclpy.task.Task
        def __del__(self):
            raise AttributeError("'Task' object has no attribute '_exception'")

    class Foreign:
        def __del__(self):
            raise AttributeError("not rclpy's")

    HalfBuilt.__del__.__module__ = "rclpy.task"
    monkeypatch.setattr(sys, "unraisablehook", ros_common.quiet_stop_unraisable)
    for stopped in (False, True):
        monkeypatch.setattr(ros_common, "stopped_by_signal", lambda: stopped)
        HalfBuilt()
        rclpy_error = capsys.readouterr().err
        Foreign()
        foreign_error = capsys.readouterr().err
        assert ("_exception" in rclpy_error) is not stopped and "Traceback" in foreign_error
