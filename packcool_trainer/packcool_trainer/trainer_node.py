"""Trainer node: PPO, HJB value iteration or HJBPPO on rollouts from simulator nodes over ROS.

The same ``train()`` loop as ``python -m packcool_trainer.train`` (validation, best.pt, CSV and
TensorBoard logs, ``resume``); only the rollout source differs (RosRolloutSource, lockstep). Every
TrainConfig field is a ROS parameter of the same name (``config/trainer.yaml``); ``n_envs`` is the
number of simulators. The plant trained on is what the first states say (grid, dt, reported parameters;
``plant.*`` for the rest), and every episode starts with a reset that asks for ``command_timeout``
(docs/plant-interface.md, "Reset, and what the trainer needs of a plant"). Publishes ``training_stats``
(TrainingStats) after every update and ``checkpoint`` (CheckpointAnnouncement) after every checkpoint,
so running controllers can hot-reload. Exits 0 when ``steps`` are done.

    python -m packcool_trainer.trainer_node --ros-args -p algorithm:=hjbppo -p sims:="['/pack']"
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import rclpy
from packcool_msgs.msg import CheckpointAnnouncement, TrainingStats
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from packcool_controller.checkpoint import CheckpointError
from packcool_ros.ros_common import (
    CHECKPOINT_QOS,
    NODE_OPTIONS,
    TRAINING_STATS_QOS,
    NodeConfigError,
    begin_closing,
    check_command_line_parameters,
    declare,
    prepare_node,
    stopped_by_signal,
)
from packcool_ros.scheduling import declare_scheduler_slice
from packcool_sim.cli import quiet_broken_pipe
from packcool_sim.ros_plant import declare_plant_parameters
from packcool_trainer.config import TrainConfig, config_fields
from packcool_trainer.ros_source import RolloutError, RosRolloutSource
from packcool_trainer.train import train

NODE_ONLY = ("n_envs",)     # set from the number of simulators, not a parameter


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__("trainer", **NODE_OPTIONS)
        declare_scheduler_slice(self)
        self.params = declare_plant_parameters(self)
        values = {}
        for item, kind in config_fields():
            if item.name in NODE_ONLY:
                continue
            default = item.default if item.default is not dataclasses.MISSING else item.default_factory()
            value = declare(self, item.name, default, item.metadata["help"])
            values[item.name] = list(value) if kind == list[int] else kind(value)
        sims = declare(self, "sims", [""], "namespaces of the simulators to collect from ('' = this namespace)")
        self.sims = [self.resolve_topic_name(s) if s else self.get_namespace() for s in sims]
        self.sims = [s.rstrip("/") if s != "/" else "" for s in self.sims]
        self.timeout = declare(self, "timeout", 10.0, "seconds to wait for a simulator", (0.1, 3600.0))
        self.startup_timeout = declare(self, "startup_timeout", 120.0, "seconds to wait for the simulators to start "
                                       "(their reset service and first state), before the first episode", (0.1, 3600.0))
        self.command_timeout = declare(self, "command_timeout", 300.0, "the lockstep watchdog each reset asks of a "
                                       "plant: longer than an update, during which the trainer sends nothing",
                                       (0.001, 3600.0))
        self.resume = declare(self, "resume", False, "continue from OUT/checkpoint.pt if present")
        try:
            self.config = TrainConfig(**values, n_envs=len(self.sims))
            self.config.validate()
        except (TypeError, ValueError) as error:
            raise NodeConfigError(str(error)) from None
        try:       # before any plant is touched: an out that cannot be written is refused here
            Path(self.config.out).mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise NodeConfigError(f"out {self.config.out}: cannot write the run folder there: "
                                  f"{error.strerror or error}") from None
        self.stats_publisher = self.create_publisher(TrainingStats, "training_stats", TRAINING_STATS_QOS)
        self.checkpoint_publisher = self.create_publisher(CheckpointAnnouncement, "checkpoint", CHECKPOINT_QOS)
        self.source = RosRolloutSource(self, self.sims, self.params, timeout=self.timeout,
                                       policy_name=self.config.algorithm, startup_timeout=self.startup_timeout,
                                       command_timeout=self.command_timeout)

    def publish_stats(self, stats: dict[str, float]) -> None:
        message = TrainingStats()
        message.header.stamp = self.get_clock().now().to_msg()
        message.algorithm = self.config.algorithm
        message.timesteps, message.update = int(stats["timesteps"]), int(stats["update"])
        message.episodes = int(stats["episodes"])
        nan = float("nan")
        message.mean_episode_reward = float(stats.get("mean_episode_reward", nan))
        message.policy_loss, message.value_loss = float(stats.get("policy_loss", nan)), float(stats.get("value_loss", nan))
        message.hjb_residual_loss = float(stats.get("mse_f", nan))
        message.hjb_anchor_loss, message.hjb_neumann_loss = float(stats.get("mse_u", nan)), float(stats.get("mse_n", nan))
        message.entropy, message.action_std = float(stats.get("entropy", nan)), float(stats["action_std"])
        message.steps_per_second = float(stats["steps_per_second"])
        self.stats_publisher.publish(message)
        self.get_logger().info(f"update {stats['update']}: {stats['timesteps']} steps, "
                               f"{stats['steps_per_second']:.0f} steps/s")

    def announce(self, path: Path, timesteps: int) -> None:
        message = CheckpointAnnouncement()
        message.header.stamp = self.get_clock().now().to_msg()
        message.path, message.algorithm, message.timesteps = str(path.resolve()), self.config.algorithm, timesteps
        self.checkpoint_publisher.publish(message)

    def train(self) -> None:
        self.get_logger().info(f"training {self.config.algorithm} on {len(self.sims)} simulator(s) {self.sims} "
                               f"for {self.config.steps} steps into {self.config.out}")
        params, note = self.source.discover(self.config.seed)
        self.get_logger().info(note)
        scored_on = self.source.validation_label()
        if self.config.validation:
            self.get_logger().info(f"validation scores on the {scored_on}, not on the plant itself, over "
                                   f"episodes of {params.episode_steps} steps (plant.episode_steps)")
        trainer = train(self.config, params, source=self.source, resume=self.resume, progress=False,
                        on_update=self.publish_stats, on_checkpoint=self.announce, scored_on=scored_on)
        self.source.save_log(Path(self.config.out) / "transitions.npy")
        self.get_logger().info(f"done: {Path(self.config.out) / 'final.pt'} after {trainer.timesteps} steps")


@quiet_broken_pipe
def main(args: list[str] | None = None) -> None:
    code = prepare_node(sys.modules[__name__], args if args is not None else sys.argv)
    if code is not None:
        sys.exit(code)
    node = None
    code = 0
    try:
        node = TrainerNode()
        check_command_line_parameters(node)
        node.train()
    except NodeConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        code = 2
    except CheckpointError as error:
        print(f"error: trainer: {error}", file=sys.stderr)
        code = 2
    except RolloutError as error:
        print(f"error: trainer: {error}", file=sys.stderr)
        code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if not stopped_by_signal():
            raise      # a fault; after SIGINT/SIGTERM it is an interrupted rclpy call (ros_common._stop_requested)
    finally:
        begin_closing()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    sys.exit(code)


if __name__ == "__main__":
    sys.exit(main())
