"""Trainer node: PPO, HJB value iteration or HJBPPO on rollouts from simulator nodes over ROS.

The same Trainer and algorithm code as ``python -m packcool_trainer.train``; only the rollout
source differs (RosRolloutSource, lockstep). Publishes ``training_stats`` (TrainingStats) after
every update and ``checkpoint`` (CheckpointAnnouncement) after every checkpoint, so running
controllers can hot-reload. Exits 0 when ``steps`` are done.

    python -m packcool_trainer.trainer_node --ros-args -p algorithm:=hjbppo -p sims:="['/pack']"
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import rclpy
from packcool_msgs.msg import CheckpointAnnouncement, TrainingStats
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from packcool_ros.ros_common import LATCHED_QOS, NODE_OPTIONS, STATE_QOS, NodeConfigError, declare, prepare_node
from packcool_sim.ros_plant import declare_plant_parameters
from packcool_trainer.config import TrainConfig
from packcool_trainer.ros_source import RolloutError, RosRolloutSource
from packcool_trainer.train import ALGORITHM_CLASSES, Trainer


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__("trainer", **NODE_OPTIONS)
        self.params = declare_plant_parameters(self)
        self.algorithm = declare(self, "algorithm", "hjbppo", "ppo, hjb-vi or hjbppo")
        if self.algorithm not in ALGORITHM_CLASSES:
            raise NodeConfigError(f"parameter algorithm must be one of {list(ALGORITHM_CLASSES)}, got {self.algorithm!r}")
        self.steps = declare(self, "steps", 1_000_000, "timesteps to train", (1, 10**12))
        self.seed = declare(self, "seed", 0, "training seed (networks, exploration, sim resets)", (0, 2**31 - 1))
        self.out = Path(declare(self, "out", "runs/trainer", "folder for checkpoints and logs"))
        sims = declare(self, "sims", [""], "namespaces of the simulators to collect from ('' = this namespace)")
        self.sims = [self.resolve_topic_name(s) if s else self.get_namespace() for s in sims]
        self.sims = [s.rstrip("/") if s != "/" else "" for s in self.sims]
        horizon = declare(self, "horizon", 1024, "transitions per update", (1, 10**7))
        epochs = declare(self, "epochs", 10, "epochs per update", (1, 1000))
        minibatch = declare(self, "minibatch_size", 64, "minibatch size", (1, 10**6))
        interval = declare(self, "checkpoint_interval", 10, "updates between checkpoints", (1, 10**6))
        self.timeout = declare(self, "timeout", 10.0, "seconds to wait for a simulator", (0.1, 3600.0))
        self.config = TrainConfig(horizon=horizon, n_envs=len(self.sims), epochs=epochs, minibatch_size=minibatch,
                                  checkpoint_interval=interval)
        try:
            self.config.validate()
        except ValueError as error:
            raise NodeConfigError(str(error)) from None
        self.stats_publisher = self.create_publisher(TrainingStats, "training_stats", STATE_QOS)
        self.checkpoint_publisher = self.create_publisher(CheckpointAnnouncement, "checkpoint", LATCHED_QOS)
        self.source = RosRolloutSource(self, self.sims, self.params, timeout=self.timeout, policy_name=self.algorithm)

    def publish_stats(self, stats: dict[str, float]) -> None:
        message = TrainingStats()
        message.header.stamp = self.get_clock().now().to_msg()
        message.algorithm = self.algorithm
        message.timesteps, message.update, message.episodes = int(stats["timesteps"]), int(stats["update"]), int(stats["episodes"])
        nan = float("nan")
        message.mean_episode_reward = float(stats.get("mean_episode_reward", nan))
        message.policy_loss, message.value_loss = float(stats.get("policy_loss", nan)), float(stats.get("value_loss", nan))
        message.hjb_residual_loss = float(stats.get("mse_f", nan))
        message.hjb_anchor_loss, message.hjb_neumann_loss = float(stats.get("mse_u", nan)), float(stats.get("mse_n", nan))
        message.entropy, message.action_std = float(stats.get("entropy", nan)), float(stats["action_std"])
        message.steps_per_second = float(stats["steps_per_second"])
        self.stats_publisher.publish(message)

    def announce(self, path: Path, timesteps: int) -> None:
        message = CheckpointAnnouncement()
        message.header.stamp = self.get_clock().now().to_msg()
        message.path, message.algorithm, message.timesteps = str(path.resolve()), self.algorithm, timesteps
        self.checkpoint_publisher.publish(message)

    def train(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        trainer = Trainer(self.algorithm, self.params, self.config, self.seed, self.out, source=self.source,
                          total_steps=self.steps)
        trainer.on_update.append(self.publish_stats)
        self.get_logger().info(f"training {self.algorithm} on {len(self.sims)} simulator(s) {self.sims} "
                               f"for {self.steps} steps")
        while trainer.timesteps < self.steps:
            stats, _ = trainer.iterate()
            self.get_logger().info(f"update {stats['update']}: {stats['timesteps']} steps, "
                                   f"{stats['steps_per_second']:.0f} steps/s")
            if trainer.update_index % self.config.checkpoint_interval == 0 or trainer.timesteps >= self.steps:
                path = trainer.save(self.out / "checkpoint.pt")
                self.announce(path, trainer.timesteps)
        final = trainer.save(self.out / "final.pt")
        self.announce(final, trainer.timesteps)
        np.save(self.out / "transitions.npy", np.asarray(self.source.log, dtype=np.int64))
        self.get_logger().info(f"done: {final}")


def main(args: list[str] | None = None) -> None:
    code = prepare_node(sys.modules[__name__], args if args is not None else sys.argv)
    if code is not None:
        sys.exit(code)
    import torch

    torch.set_num_threads(1)
    node = None
    code = 0
    try:
        node = TrainerNode()
        node.train()
    except NodeConfigError as error:
        print(f"configuration error: {error}", file=sys.stderr)
        code = 2
    except RolloutError as error:
        print(f"trainer: {error}", file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(code)


if __name__ == "__main__":
    main()
