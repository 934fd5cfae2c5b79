"""The ROS 2 system with real processes: run_system, bad commands, watchdog, recorder, trainer."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from packcool_msgs.msg import CoolingCommand, EpisodeSummary, PackState
from ros_util import REPO, node_command, spin_until

from packcool_bag.reader import read_episodes
from packcool_controller.classical import PIPolicy
from packcool_controller.evaluate import evaluate_policy
from packcool_ros.ros_common import COMMAND_QOS, DIAGNOSTICS_QOS, EPISODE_QOS, STATE_QOS
from packcool_sim.plant import PlantParameters, sample_coefficients


class Listener:
    """Collects states, summaries and diagnostics of one namespace."""

    def __init__(self, node, namespace: str) -> None:
        self.states: list[PackState] = []
        self.summaries: list[EpisodeSummary] = []
        self.diagnostics: list = []
        self.subscriptions = [
            node.create_subscription(PackState, f"{namespace}/state", self.states.append, STATE_QOS),
            node.create_subscription(EpisodeSummary, f"{namespace}/episode", self.summaries.append, EPISODE_QOS),
            node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.diagnostics.extend(m.status),
                                     DIAGNOSTICS_QOS),
        ]
        self.node = node

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.node.destroy_subscription(subscription)

    def latest_diagnostic(self, name_part: str) -> dict[str, str] | None:
        for status in reversed(self.diagnostics):
            if name_part in status.name:
                return {kv.key: kv.value for kv in status.values} | {"_level": status.level, "_message": status.message}
        return None


@pytest.mark.ros
def test_run_system_episode_matches_in_process_evaluation(tmp_path):
    result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "2", "--seed", "3",
                             "--out", str(tmp_path), "--timeout", "600"], cwd=REPO, capture_output=True, text=True,
                            timeout=660)
    assert result.returncode == 0, result.stdout + result.stderr
    run_dir = next(tmp_path.iterdir())
    summary = json.loads((run_dir / "summary.json").read_text())
    params = PlantParameters()
    coefficients = np.stack([sample_coefficients(np.random.default_rng(s), params) for s in (3, 4)])
    expected = evaluate_policy(PIPolicy(params.dt), coefficients, params).per_ic
    got = [episode["cumulative_reward"] for episode in summary["episodes"]]
    assert got == pytest.approx(expected.tolist(), rel=1e-9)
    assert all(e["fail_safe_steps"] == 0 and e["rejected_commands"] == 0 for e in summary["episodes"])
    assert (run_dir / "bag" / "metadata.yaml").exists() and list((run_dir / "bag").glob("*.mcap"))
    assert (run_dir / "trajectory_episode0.png").stat().st_size > 10_000
    assert (run_dir / "config" / "plant.yaml").exists()
    assert "cumulative reward" in result.stdout and "bag:" in result.stdout

    from rosbags.highlevel import AnyReader

    from packcool_bag.typestore import packcool_typestore
    with AnyReader([run_dir / "bag"], default_typestore=packcool_typestore()) as reader:
        topics = {c.topic: c.msgcount for c in reader.connections}
        connections = [c for c in reader.connections if c.topic.startswith("/pack/cooling_command_")]   # the run's
        commands = [(m.episode, m.step, m.sigma) for m in (reader.deserialize(raw, c.msgtype) for c, _, raw in
                                                           reader.messages(connections=connections))]
    assert topics["/pack/state"] >= 2002 and topics["/pack/episode"] == 2
    # one answer per step, in order; a state re-sent while its answer was on the way (a loaded machine) gets
    # the same answer again, which the sim drops: the bag records both
    answers = [command for index, command in enumerate(commands) if index == 0 or command != commands[index - 1]]
    assert [(episode, step) for episode, step, _ in answers] == [(e, s) for e in range(2) for s in range(1000)]
    episodes = list(read_episodes(run_dir / "bag"))
    assert [e.episode for e in episodes] == [0, 1] and all(e.steps == 1000 and e.truncated for e in episodes)
    assert [e.cumulative_reward for e in episodes] == pytest.approx(expected.tolist(), rel=1e-9)
    for episode in episodes:      # the recorded fields reproduce the recorded rewards
        assert np.allclose(episode.recomputed_reward, episode.reward, rtol=1e-12)
    # the recorder writes in batches, each message at the middleware's time of reception, in that order: in the
    # file itself (not sorted by a reader) times never go back
    from mcap.reader import make_reader
    with next((run_dir / "bag").glob("*.mcap")).open("rb") as file:
        records = [(channel.topic, message.log_time) for _, channel, message in
                   make_reader(file).iter_messages(log_time_order=False)]
    assert np.all(np.diff([log_time for _, log_time in records]) >= 0)
    assert sum(topic.startswith("/pack/cooling_command_") for topic, _ in records) == len(commands)


@pytest.mark.ros
def test_malformed_config_exits_2_with_one_line(tmp_path):
    config = tmp_path / "config"
    config.mkdir()
    (config / "plant.yaml").write_text("/**:\n  ros__parameters:\n    plant:\n      nx: 101\n      dt: 0.5\n")
    result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--config", str(config),
                             "--out", str(tmp_path / "runs")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "sigma dt / dx" in lines[0] and "Traceback" not in result.stderr
    (config / "plant.yaml").write_text("/**:\n  ros__parameters:\n    plant: [1, 2\n")
    result = subprocess.run([sys.executable, "run_system.py", "--config", str(config)], cwd=REPO,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1


def test_node_refuses_out_of_range_parameter(processes):
    process = processes.start("sim", node_command("packcool_sim.sim_node", "/bad", "fail_safe_sigma:=3.0"))
    assert process.wait(timeout=60) == 2
    assert "fail_safe_sigma" in processes.log("sim")


def thread_slices(pid: int) -> list[int]:
    """The scheduler slice in ns of each thread of ``pid``, where /proc reports it (else empty)."""
    slices = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            lines = (task / "sched").read_text().splitlines()
        except OSError:
            continue                     # the thread ended
        slices += [int(line.split(":")[1]) for line in lines if line.startswith("se.slice")]
    return slices


def test_scheduler_slice_is_granted_to_every_thread_and_inherited_and_zero_restores_the_default():
    """request_scheduler_slice on this kernel: each thread's slice as asked, a thread started after it inherits it,
    and 0 gives back the kernel's default (checked where /proc reports slices)."""
    script = textwrap.dedent("""
        import threading, time
        from pathlib import Path
        from packcool_ros.scheduling import request_scheduler_slice
        def slice_now():
            line = [l for l in Path(f"/proc/self/task/{threading.get_native_id()}/sched").read_text().splitlines()
                    if l.startswith("se.slice")]
            return int(line[0].split(":")[1]) if line else None
        before = slice_now()
        sleeper = threading.Thread(target=time.sleep, args=(1.0,)); sleeper.start()
        taken, outcome = request_scheduler_slice(0.0003)
        print(taken, outcome)
        later = []
        thread = threading.Thread(target=lambda: later.append(slice_now())); thread.start(); thread.join()
        print(before, slice_now(), later[0])
        request_scheduler_slice(0.0)
        print(slice_now())
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert result.returncode == 0, result.stderr
    outcome, values, restored = result.stdout.strip().splitlines()
    assert outcome.startswith("True ") and "requested on" in outcome and "refused" not in outcome, outcome
    before, now, inherited = values.split()
    if before == "None":
        pytest.skip("this kernel does not report scheduler slices in /proc")
    assert (int(now), int(inherited)) == (300_000, 300_000)
    assert int(restored) == int(before)


def test_bad_commands_rejected_counted_and_state_untouched(ros_node, processes):
    namespace = "/badcmd"
    listener = Listener(ros_node, namespace)
    publisher = ros_node.create_publisher(CoolingCommand, f"{namespace}/cooling_command", COMMAND_QOS)
    processes.start("sim", node_command("packcool_sim.sim_node", namespace, "scheduler_slice:=2e-4", node_file="sim.yaml"))
    assert spin_until(ros_node, lambda: listener.states and publisher.get_subscription_count() > 0, 60)
    slices = thread_slices(processes.running["sim"].pid)
    if slices:                           # the kernel reports slices (scheduler debugging): every thread has the one asked
        assert set(slices) == {200_000}, slices
    first = listener.states[0]
    for sigma, step in ((float("nan"), 0), (float("inf"), 0), (-3.0, 0), (7.0, 0), (0.5, 5)):
        command = CoolingCommand(episode=first.episode, step=step, sigma=sigma, policy="test")
        publisher.publish(command)
    assert spin_until(ros_node, lambda: (d := listener.latest_diagnostic("sim")) is not None
                      and d["rejected_commands"] == "5", 20)
    assert all(s.step == 0 for s in listener.states)              # nothing advanced the plant
    publisher.publish(CoolingCommand(episode=first.episode, step=0, sigma=0.5, policy="test"))
    assert spin_until(ros_node, lambda: any(s.step == 1 for s in listener.states), 20)
    stepped = next(s for s in listener.states if s.step == 1)
    assert stepped.sigma == 0.5 and not stepped.fail_safe
    assert np.all(np.isfinite(stepped.u)) and np.all(np.isfinite(stepped.w))
    listener.close()


def test_watchdog_fail_safe_after_controller_kill_and_restart(ros_node, processes):
    namespace = "/watchdog"
    listener = Listener(ros_node, namespace)
    processes.start("sim", node_command("packcool_sim.sim_node", namespace, "command_timeout:=0.3", node_file="sim.yaml"))
    controller = node_command("packcool_controller.controller_node", namespace, "policy:=pi")
    processes.start("controller", controller)
    assert spin_until(ros_node, lambda: len(listener.states) > 300, 90)
    processes.running["controller"].send_signal(signal.SIGKILL)
    processes.running["controller"].wait()
    killed_at = len(listener.states)
    assert spin_until(ros_node, lambda: len({s.step for s in listener.states[killed_at:] if s.fail_safe}) >= 3, 10)
    fail_safe = [s for s in listener.states[killed_at:] if s.fail_safe]
    assert all(s.sigma == 1.0 for s in fail_safe)
    fail_safe_steps = sorted({s.step for s in fail_safe})
    assert spin_until(ros_node, lambda: (d := listener.latest_diagnostic("sim")) is not None and d["_level"] == b"\x01", 5)
    processes.start("controller2", controller)
    restarted_at = len(listener.states)
    assert spin_until(ros_node, lambda: sum(not s.fail_safe for s in listener.states[restarted_at:]) > 50, 90)
    tail = listener.states[-20:]
    assert not any(s.fail_safe for s in tail)
    assert all(np.all(np.isfinite(s.u)) for s in listener.states)
    # the plant kept advancing under the fail-safe (retransmits of a waiting state share a step)
    assert len(fail_safe_steps) >= 3 and np.all(np.diff(fail_safe_steps) == 1)
    listener.close()


def test_controller_rejects_malformed_states(ros_node, processes):
    namespace = "/malformed"
    commands: list[CoolingCommand] = []
    diagnostics: list = []
    ros_node.create_subscription(CoolingCommand, f"{namespace}/cooling_command", commands.append, COMMAND_QOS)
    ros_node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diagnostics.extend(m.status), DIAGNOSTICS_QOS)
    publisher = ros_node.create_publisher(PackState, f"{namespace}/state", STATE_QOS)
    processes.start("controller", node_command("packcool_controller.controller_node", namespace, "policy:=pi"))
    assert spin_until(ros_node, lambda: publisher.get_subscription_count() > 0, 60)
    # the controller's subscription can match our publisher after ours matched it (discovery matches the
    # two ends apart; a volatile reader drops what came first): knock with step 0 until it is answered
    knock = PackState(episode=0, step=0, dx=0.01, dt=0.01, u=[0.1] * 101, w=[-5.0] * 101)
    deadline = time.monotonic() + 60
    while not commands and time.monotonic() < deadline:
        publisher.publish(knock)
        spin_until(ros_node, lambda: bool(commands), 0.5)
    assert commands, processes.log("controller")
    spin_until(ros_node, lambda: False, 0.3)          # answers to knocks still in flight
    commands.clear()
    good = PackState(episode=0, step=1, dx=0.01, dt=0.01, u=[0.1] * 101, w=[-5.0] * 101)
    short = PackState(episode=0, step=2, dx=0.01, dt=0.01, u=[0.1] * 50, w=[-5.0] * 101)   # u and w disagree
    nan = PackState(episode=0, step=3, dx=0.01, dt=0.01, u=[float("nan")] * 101, w=[-5.0] * 101)
    # another grid (51 nodes, dx = 0.02) is resampled, not rejected: same answer as on 101 nodes
    coarse = PackState(episode=0, step=4, dx=0.02, dt=0.01, u=[0.1] * 51, w=[-5.0] * 51)
    # the bad ones and the good one, then (once that is answered) the coarse one: states taken together get one
    # decision, for the newest (the controller's superseding rule), so the coarse state waits for the answer
    for message in (short, nan, good):
        publisher.publish(message)
    assert spin_until(ros_node, lambda: len(commands) >= 1, 20), processes.log("controller")
    publisher.publish(coarse)
    assert spin_until(ros_node, lambda: len(commands) >= 2, 20), processes.log("controller")
    assert [c.step for c in commands] == [1, 4] and 0.0 <= commands[0].sigma <= 1.0
    def rejected() -> bool:
        values = [{kv.key: kv.value for kv in s.values} for s in diagnostics if "controller" in s.name]
        return any(v.get("rejected_states") == "2" for v in values)
    assert spin_until(ros_node, rejected, 10)


def test_recorder_sigterm_finalises_and_sigkill_keeps_all_but_the_last_second(ros_node, processes, tmp_path):
    from mcap.exceptions import EndOfFile
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    namespace = "/rec"
    publisher = ros_node.create_publisher(PackState, f"{namespace}/state", STATE_QOS)
    results = {}
    for how in ("term", "kill"):
        bag = tmp_path / f"bag_{how}"
        processes.start(f"recorder_{how}", node_command("packcool_bag.recorder_node", namespace, f"bag_path:={bag}"))
        assert spin_until(ros_node, lambda: publisher.get_subscription_count() > 0, 60)
        time.sleep(1.0)
        sent = 0
        start = time.monotonic()
        while time.monotonic() - start < 3.0:
            publisher.publish(PackState(episode=1, step=sent, dx=0.01, u=[float(sent)] * 101, w=[0.0] * 101))
            sent += 1
            rclpy.spin_once(ros_node, timeout_sec=0.002)
        time.sleep(1.5)           # let the recorder receive and flush everything
        rate = sent / 3.0
        processes.stop(f"recorder_{how}", signal.SIGTERM if how == "term" else signal.SIGKILL)
        results[how] = (bag, sent, rate)
    bag, sent, _ = results["term"]
    with Reader(bag) as reader:
        assert reader.message_count == sent
        (connection,) = [c for c in reader.connections if c.topic == f"{namespace}/state"]
        assert connection.ext.offered_qos_profiles and connection.msgcount == sent
    with open(next(bag.glob("*.mcap")), "rb") as handle:
        decoded = [m for _, _, _, m in make_reader(handle, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert [m.step for m in decoded] == list(range(sent))
    bag, sent, rate = results["kill"]
    assert not (bag / "metadata.yaml").exists()
    steps = []
    decoders, schemas, channels = DecoderFactory(), {}, {}
    with open(next(bag.glob("*.mcap")), "rb") as handle:
        try:                      # a killed writer leaves no footer: read record by record up to the cut
            for record in StreamReader(handle).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and channels[record.channel_id].topic == f"{namespace}/state":
                    schema = schemas[channels[record.channel_id].schema_id]
                    steps.append(decoders.decoder_for("cdr", schema)(record.data).step)
        except EndOfFile:
            pass
    assert steps == list(range(len(steps)))
    assert len(steps) >= sent - rate * 1.0


@pytest.mark.parametrize("one_process", [False, True])
def test_several_sims_side_by_side_and_trainer_sees_every_transition_once(ros_node, processes, tmp_path, one_process):
    """Two sims (two processes, or one with the sim node's ``namespaces``), one trainer, one recorder for both (its
    ``namespaces``): every state the trainer took is in the bag."""
    namespaces = ["/p1", "/p2"]
    listeners = [Listener(ros_node, ns) for ns in namespaces]
    processes.start("recorder", node_command("packcool_bag.recorder_node", "/", f"bag_path:={tmp_path / 'bag'}",
                                             "namespaces:=[p1, p2]"))

    def recorded(topic: str) -> bool:
        return any(info.node_name == "recorder" for info in ros_node.get_subscriptions_info_by_topic(topic))

    assert spin_until(ros_node, lambda: all(recorded(f"{ns}/state") and recorded(f"{ns}/cooling_command")
                                            for ns in namespaces), 60), processes.log("recorder")
    if one_process:
        processes.start("sims", node_command("packcool_sim.sim_node", "/", "command_timeout:=300.0",
                                             "clock_topic:=clock", "namespaces:=[p1, p2]", node_file="sim.yaml"))
    for ns in [] if one_process else namespaces:
        processes.start(f"sim{ns[1:]}", node_command("packcool_sim.sim_node", ns, "command_timeout:=300.0",
                                                     f"clock_topic:={ns}/clock", node_file="sim.yaml"))
    # the test's own listeners must be matched before the trainer starts the episodes, or they miss the first states
    assert spin_until(ros_node, lambda: all(each.subscriptions[0].get_publisher_count() > 0 for each in listeners), 60)
    time.sleep(1.0)
    out = tmp_path / "training"
    trainer = processes.start("trainer", node_command(
        "packcool_trainer.trainer_node", "/", "algorithm:=ppo", "steps:=2048", "horizon:=512", "epochs:=2",
        "minibatch_size:=128", f"out:={out}", "sims:=['/p1', '/p2']", "seed:=5"))
    deadline = time.monotonic() + 240
    while trainer.poll() is None and time.monotonic() < deadline:
        rclpy.spin_once(ros_node, timeout_sec=0.05)
    assert trainer.returncode == 0, processes.log("trainer")
    spin_until(ros_node, lambda: False, 1.0)
    log = np.load(out / "transitions.npy")
    assert (out / "final.pt").exists()
    for index, listener in enumerate(listeners):
        taken = [tuple(row[1:]) for row in log if row[0] == index]
        assert len(taken) == len(set(taken)), "duplicates"
        episodes = sorted({e for e, _ in taken})
        for episode in episodes:
            steps = sorted(s for e, s in taken if e == episode)
            assert steps == list(range(len(steps))), "gap in the steps"
        published = {(s.episode, s.step) for s in listener.states if s.episode in episodes}
        assert set(taken) <= published
        assert len(taken) == 2048 // 2 + len(episodes)       # one per command, plus each episode's first state
        listener.close()
    assert processes.stop("recorder") == 0, processes.log("recorder")
    in_bag = {(episode.topic, int(episode.episode), int(step)) for episode in read_episodes(tmp_path / "bag")
              for step in episode.step}
    for index, namespace in enumerate(namespaces):
        taken = {(f"{namespace}/state", int(row[1]), int(row[2])) for row in log if row[0] == index}
        assert taken <= in_bag, sorted(taken - in_bag)[:5]


@pytest.mark.ros
@pytest.mark.parametrize("policy", ["hjb-greedy", "pi"])
def test_controller_keeps_the_lumped_plant_bounded_where_no_cooling_runs_away(tmp_path, policy):
    """The unchanged controller node on the 8-cell lumped plant (resampled to its 101-node grid), 20 s."""
    import shutil

    import yaml

    config = tmp_path / "config"
    shutil.copytree(REPO / "config", config)
    plant = yaml.safe_load((config / "plant.yaml").read_text())
    plant["/**"]["ros__parameters"]["plant"]["episode_steps"] = 2000
    (config / "plant.yaml").write_text(yaml.safe_dump(plant))
    results = {}
    for label, extra in ((policy, ["--policy", policy]), ("off", ["--policy", "constant", "--sigma", "0"])):
        result = subprocess.run([sys.executable, "run_system.py", *extra, "--plant", "lumped", "--config", str(config),
                                 "--no-record", "--out", str(tmp_path / label), "--timeout", "600"], cwd=REPO,
                                capture_output=True, text=True, timeout=660)
        assert result.returncode == 0, result.stdout + result.stderr
        (episode,) = json.loads(next((tmp_path / label).iterdir()).joinpath("summary.json").read_text())["episodes"]
        results[label] = episode
    controlled, off = results[policy], results["off"]
    assert controlled["truncated"] and controlled["steps"] == 2000 and max(abs(controlled["u_min"]), controlled["u_max"]) < 10
    assert off["terminated"] or off["u_max"] > 20.0           # thermal runaway (blow-up ends the episode)
