"""The trainer's rollout source over ROS against a plant written here from the interface (not packcool's sim):
a reset whose response is lost is asked again."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from packcool_msgs.msg import PackState
from packcool_msgs.srv import ResetEpisode
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

from packcool_ros.ros_common import STATE_QOS
from packcool_ros.wire import StateEncoder
from packcool_sim.plant import PlantParameters
from packcool_trainer import ros_source
from packcool_trainer.ros_source import RosRolloutSource

NX = 11


class SlowResetPlant:
    """A plant node whose first reset is answered only after ``delay`` s (as if its response were lost), and
    every reset after ``every`` s; with ``threads`` 1 it answers its requests one after the other, as the sim
    does. Each reset starts a new episode and publishes its first state (raw PackState bytes)."""

    def __init__(self, namespace: str, delay: float, every: float = 0.0, threads: int = 2) -> None:
        self.node = rclpy.create_node("slow_reset_plant", namespace=namespace)
        self.delay, self.every, self.episode, self.requests = delay, every, 0, 0
        self.lock, self.closing, self.idle = threading.Lock(), threading.Event(), threading.Semaphore(threads)
        self.threads = threads
        group = ReentrantCallbackGroup()
        self.publisher = self.node.create_publisher(PackState, "state", STATE_QOS)
        self.service = self.node.create_service(ResetEpisode, "reset", self.on_reset, callback_group=group)
        self.encoder = StateEncoder("fake", NX, 0, ("fake", [], np.zeros(0), np.zeros(0)))
        self.executor = MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def on_reset(self, request, response):
        with self.idle:
            return self._reset(request, response)

    def _reset(self, request, response):
        with self.lock:
            self.requests += 1
            first = self.requests == 1
            self.episode += 1
            episode = self.episode
        if self.closing.wait(self.delay if first else self.every):
            return response                  # the test is over: no state for a node being destroyed
        u = np.linspace(0.0, 1.0, NX) * request.seed
        self.publisher.publish(self.encoder.encode((0, 0), episode, 0, (0.0, 0.01, 0.0, 1.0 / (NX - 1)), u,
                                                   np.zeros(NX), 0.0, 0.0, (False, False, False)))
        response.success = True
        response.state.episode, response.state.step = episode, 0
        return response

    def close(self) -> None:
        self.closing.set()
        for _ in range(self.threads):
            self.idle.acquire(timeout=5.0)     # the callbacks under way have returned their responses
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture
def slow_plant(ros_node):
    plant = SlowResetPlant("/slow_reset", delay=3.0 * ros_source.RESET_RESEND)
    yield plant
    plant.close()


def test_a_reset_whose_response_does_not_come_is_asked_again(ros_node, slow_plant):
    source = RosRolloutSource(ros_node, ["/slow_reset"], PlantParameters(nx=NX), timeout=10.0, startup_timeout=20.0)
    start = time.monotonic()
    params, note = source.discover(seed=3)
    elapsed = time.monotonic() - start
    assert source.resent_resets == 1 and slow_plant.requests == 2
    assert elapsed < 2.5 * ros_source.RESET_RESEND          # did not wait for the first response
    assert source.current[0].episode == 2                   # the episode of the response that came
    observation = source.discovered[1]
    np.testing.assert_allclose(observation[0, :NX], np.linspace(0.0, 1.0, NX) * 3)   # its state, seed 3
    assert params.nx == NX and "plant 'fake'" in note


def test_a_plant_slower_than_the_resend_interval_is_asked_less_and_less_often(ros_node, monkeypatch):
    """Every reset takes 0.5 s, answered one after the other, the re-send interval 0.2 s: asked again at 0.2,
    0.6, 1.4 s (doubling), the plant catches up with the latest request, whose episode is taken; re-sent every
    0.2 s it would never catch up before the timeout."""
    monkeypatch.setattr(ros_source, "RESET_RESEND", 0.2)
    plant = SlowResetPlant("/slow_every_reset", delay=0.5, every=0.5, threads=1)
    try:
        source = RosRolloutSource(ros_node, ["/slow_every_reset"], PlantParameters(nx=NX), timeout=10.0,
                                  startup_timeout=10.0)
        start = time.monotonic()
        source.discover(seed=4)
        elapsed = time.monotonic() - start
        assert elapsed < 4.0 and 2 <= source.resent_resets <= 4, (elapsed, source.resent_resets)
        assert source.current[0].episode == plant.requests == source.resent_resets + 1   # the latest request's
        np.testing.assert_allclose(source.discovered[1][0, :NX], np.linspace(0.0, 1.0, NX) * 4)
    finally:
        plant.close()
