"""packcool_msgs over real DDS: publisher here, subscriber / server in another process."""

from __future__ import annotations

import json
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from packcool_msgs.msg import CheckpointAnnouncement, CoolingCommand, EpisodeSummary, PackState, TrainingStats
from packcool_msgs.srv import ResetEpisode

HELPER = str(Path(__file__).with_name("ros_echo.py"))
RNG = np.random.default_rng(12345)
FIELD = RNG.standard_normal(101) * 1e3 + np.array([np.pi] * 101)   # arbitrary bits in every mantissa


def pack_state() -> PackState:
    message = PackState()
    message.header.stamp.sec, message.header.stamp.nanosec, message.header.frame_id = 12, 345, "pack"
    message.episode, message.step, message.t, message.dt = 3, 417, 4.17, 0.01
    message.x0, message.dx = 0.0, 0.01
    message.u = FIELD.tolist()
    message.w = (-FIELD).tolist()
    message.sigma, message.reward = 0.123456789, -987.654321
    message.terminated, message.truncated, message.fail_safe = False, True, True
    message.plant, message.plant_parameters = "pde", [0.01, 2.0, -5.0, 0.1]
    return message


def cooling_command() -> CoolingCommand:
    message = CoolingCommand()
    message.episode, message.step, message.sigma, message.policy = 3, 417, 1.0 / 3.0, "hjbppo"
    return message


def episode_summary() -> EpisodeSummary:
    message = EpisodeSummary()
    message.episode, message.seed, message.coefficients, message.steps = 9, -1, FIELD[:10].tolist(), 1000
    message.cumulative_reward, message.u_min, message.u_max, message.u_mean = -823.03, -2.5, 3.25, 0.1
    message.sigma_mean, message.rejected_commands, message.fail_safe_steps = 0.2, 4, 12
    message.terminated, message.truncated, message.policy = False, True, "pi"
    return message


def training_stats() -> TrainingStats:
    message = TrainingStats()
    message.algorithm, message.timesteps, message.update, message.episodes = "hjbppo", 10**6 + 7, 977, 1000
    message.mean_episode_reward, message.policy_loss, message.value_loss = -900.5, -0.01, 2e-5
    message.hjb_residual_loss, message.hjb_anchor_loss, message.hjb_neumann_loss = 1e-5, 1e-7, 3e-9
    message.entropy, message.action_std, message.steps_per_second = float("nan"), 0.3, 2000.0
    return message


def checkpoint_announcement() -> CheckpointAnnouncement:
    message = CheckpointAnnouncement()
    message.path, message.algorithm, message.timesteps = "/tmp/run/checkpoint.pt", "ppo", 5120
    return message


CASES = [("packcool_msgs/msg/PackState", pack_state), ("packcool_msgs/msg/CoolingCommand", cooling_command),
         ("packcool_msgs/msg/EpisodeSummary", episode_summary), ("packcool_msgs/msg/TrainingStats", training_stats),
         ("packcool_msgs/msg/CheckpointAnnouncement", checkpoint_announcement)]


def expected_plain(message) -> dict:
    sys.path.insert(0, str(Path(HELPER).parent))
    from ros_echo import to_plain

    return to_plain(message)


def wait_ready(process: subprocess.Popen, timeout: float = 120.0) -> None:
    """The helper's READY line (a hung helper fails the test after ``timeout`` instead of blocking it)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not select.select([process.stdout], [], [], max(deadline - time.monotonic(), 0.0))[0]:
            break
        line = process.stdout.readline()
        if line.strip() == "READY":
            return
        if process.poll() is not None:
            raise AssertionError(f"helper exited early: {process.stderr.read()}")
    raise AssertionError("helper did not become ready")


@pytest.mark.parametrize("type_name,build", CASES, ids=[c[0].rsplit("/", 1)[1] for c in CASES])
def test_message_survives_dds_exactly(ros_node, type_name, build):
    message = build()
    topic = f"/test_{type_name.rsplit('/', 1)[1].lower()}"
    process = subprocess.Popen([sys.executable, HELPER, "sub", type_name, topic], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_ready(process)
        publisher = ros_node.create_publisher(type(message), topic, 10)
        deadline = time.monotonic() + 30.0
        while process.poll() is None and time.monotonic() < deadline:
            publisher.publish(message)
            rclpy.spin_once(ros_node, timeout_sec=0.05)
        output, errors = process.communicate(timeout=10)
        assert process.returncode == 0, errors
        received = json.loads(output.strip().splitlines()[-1])
        assert received == expected_plain(message)
        if type_name.endswith("PackState"):
            u = np.array([float.fromhex(v) for v in received["u"]])
            assert u.shape == (101,) and np.array_equal(u.view(np.uint64), FIELD.view(np.uint64))
        ros_node.destroy_publisher(publisher)
    finally:
        if process.poll() is None:
            process.kill()


def test_reset_service_round_trips_across_processes(ros_node):
    process = subprocess.Popen([sys.executable, HELPER, "serve", "/test_reset"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_ready(process)
        client = ros_node.create_client(ResetEpisode, "/test_reset")
        assert client.wait_for_service(timeout_sec=30.0), "service never appeared"
        request = ResetEpisode.Request()
        request.seed = 42
        request.coefficients = FIELD[:10].tolist()
        # wait_for_service sees the server's request reader; its response writer may match this client's reader
        # later, and a response sent before that is lost (a clean-clone CI run, once): call again (the server's
        # answer does not depend on how often it is asked)
        response = None
        for _ in range(6):
            future = client.call_async(request)
            rclpy.spin_until_future_complete(ros_node, future, timeout_sec=5.0)
            response = future.result()
            if response is not None:
                break
            client.remove_pending_request(future)
        assert response is not None
        assert response.success and response.message == "seed 42"
        assert response.state.episode == 7 and response.state.t == 0.1 + 0.2
        assert np.array_equal(np.asarray(response.state.u), 2.0 * FIELD[:10])
        assert np.array_equal(np.asarray(response.state.w), FIELD[:10][::-1])
    finally:
        end(process)


def end(process: subprocess.Popen) -> None:
    """SIGTERM, and SIGKILL if it has not exited within 60 s: a failing test leaves no helper behind."""
    process.terminate()
    try:
        process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def test_answer_wait_takes_each_message_as_it_comes_and_gives_the_executor_its_turn(ros_node):
    """The lockstep hot path (packcool_ros.ros_common.AnswerWait): a message already queued is taken at once, a wait
    with nothing to take ends at its timeout, only subscriptions with a message are reported ready, and run()
    hands over each message until its handler says stop, or after ANSWER_WAIT without one."""
    from packcool_ros.ros_common import ANSWER_WAIT, COMMAND_QOS, AnswerWait

    publishers = [ros_node.create_publisher(CoolingCommand, f"answer_wait_{i}", COMMAND_QOS) for i in range(2)]
    subscriptions = [ros_node.create_subscription(CoolingCommand, f"answer_wait_{i}", lambda _: None, COMMAND_QOS)
                     for i in range(2)]
    deadline = time.monotonic() + 10.0
    while any(p.get_subscription_count() < 1 for p in publishers) and time.monotonic() < deadline:
        time.sleep(0.01)
    wait = AnswerWait(ros_node, *subscriptions)
    start = time.monotonic()
    assert wait.wait(0.05) == [] and 0.04 < time.monotonic() - start < 1.0
    publishers[1].publish(CoolingCommand(step=7))
    assert wait.wait(5.0) == [subscriptions[1]]
    first = AnswerWait(ros_node, subscriptions[1])
    assert first.next(5.0).step == 7 and first.next(0.01) is None
    for step in range(5):
        publishers[0].publish(CoolingCommand(step=step))
    handled: list[int] = []
    start = time.monotonic()
    AnswerWait(ros_node, subscriptions[0]).run(lambda message: handled.append(message.step) or message.step < 2)
    assert handled == [0, 1, 2]                        # stopped where its handler said so
    AnswerWait(ros_node, subscriptions[0]).run(lambda message: handled.append(message.step) or True)
    assert handled == [0, 1, 2, 3, 4]                  # the rest, then ANSWER_WAIT without a message ends it
    assert time.monotonic() - start < 1.0 + ANSWER_WAIT
