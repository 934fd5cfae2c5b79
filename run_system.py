"""Run the packcool system: simulator, controller (or trainer) and recorder as separate processes.

    python run_system.py --policy hjbppo                 # one episode, recorded, with the shipped HJBPPO
    python run_system.py --policy pi --episodes 3 --seed 7 --mode realtime --real-time-factor 5

Writes runs/<timestamp>-<policy>/: the bag (rosbag2 + MCAP), the configuration used, summary.json
and the trajectory figure of each episode. Exit code 0 on success, 1 if a node failed, 2 on an
invalid configuration or checkpoint (one `error:` line). SIGINT (Ctrl-C), SIGTERM and SIGHUP stop
everything cleanly: the bag is finalised and summary.json written. The nodes never outlive the
launcher, even a SIGKILL of it (see docs/system.md). Any python3 works: the script re-executes
itself with the project's .venv python.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import shutil
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parent
DEFAULT_DOMAIN_ID = "42"
NAMESPACE = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
STARTUP_SECONDS = 120.0  # the longest the nodes may take to start and match each other
LIVE_PORT = 8765         # the Foxglove WebSocket default
DISCOVERY_SECONDS = 1.0  # listening for the nodes of another run in the namespace before starting ours
FORGED_LINES = 5         # forged episode summaries printed one by one; the rest are only counted
NODE_NAMES = ("sim", "controller", "trainer", "recorder")


def use_project_python() -> None:
    """Re-execute with the venv that `make setup` made, unless this interpreter already has packcool and rclpy."""
    if importlib.util.find_spec("rclpy") and importlib.util.find_spec("packcool_sim.config"):
        return
    venv_python = REPO / ".venv" / "bin" / "python"
    if not venv_python.exists() or Path(sys.prefix).resolve() == venv_python.parent.parent.resolve():
        print(f"error: packcool is not set up in {REPO}: run `make setup` there first", file=sys.stderr)
        sys.exit(2)
    os.execv(venv_python, [str(venv_python), str(Path(__file__).resolve()), *sys.argv[1:]])


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one `error:` line (no usage block) for a bad option."""

    def error(self, message: str) -> None:
        print(f"error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    from packcool_controller.names import ALGORITHMS, POLICY_NAMES
    from packcool_controller.options import ControllerOptions

    parser = ArgumentParser(description="Run simulator + controller + recorder over ROS 2.")
    parser.add_argument("--policy", default="hjbppo",
                        choices=POLICY_NAMES)
    parser.add_argument("--checkpoint", help="checkpoint for a learned policy (default: the shipped one)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="episode k starts from the IC drawn with seed + k")
    parser.add_argument("--mode", choices=["lockstep", "realtime"],
                        help="default: sim.yaml's mode, else lockstep")
    parser.add_argument("--rate", type=float, help="realtime: steps per second at real-time factor 1 (default 1/dt)")
    parser.add_argument("--real-time-factor", type=float, default=1.0)
    parser.add_argument("--no-record", action="store_true", help="do not start the recorder")
    parser.add_argument("--live", nargs="?", type=int, const=LIVE_PORT, metavar="PORT",
                        help=f"serve the run live to Foxglove (WebSocket, default port {LIVE_PORT}; 0: any free "
                             f"port, see RUN/live.log); layout: config/foxglove_layout.json")
    parser.add_argument("--train", choices=ALGORITHMS, help="run the trainer node instead of a controller")
    parser.add_argument("--train-steps", type=int, default=20480,
                        help="with --train: timesteps to train (default 20480; trainer.yaml's steps are overridden)")
    parser.add_argument("--train-out", type=Path, help="with --train: the trainer's folder (default RUN/training)")
    parser.add_argument("--resume", action="store_true", help="with --train: continue from TRAIN_OUT/checkpoint.pt")
    parser.add_argument("--config", type=Path, default=REPO / "config", help="folder with plant.yaml, sim.yaml, ...")
    parser.add_argument("--namespace", default="/pack")
    parser.add_argument("--plant", choices=["pde", "lumped"], default="pde",
                        help="pde: the packcool PDE stepper; lumped: N cells in a coolant loop (scipy ODEs)")
    parser.add_argument("--out", type=Path, default=REPO / "runs", help="parent folder of the run folder")
    parser.add_argument("--timeout", type=float, default=0.0, help="give up after this many wall seconds (0 = never)")
    parser.add_argument("--figures", type=int, default=3,
                        help="trajectory figures for the first N episodes, drawn from the bag (default 3; 0 = none)")
    ControllerOptions.add_arguments(parser, defaults=False)   # not given: controller.yaml, else the defaults
    args = parser.parse_args(argv)
    try:
        ControllerOptions.from_arguments(args)
    except ValueError as error:
        parser.error(str(error))
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.train_steps < 1:
        parser.error("--train-steps must be >= 1")
    if args.figures < 0:
        parser.error(f"--figures must be >= 0, got {args.figures}")
    if args.rate is not None and not args.rate > 0:
        parser.error(f"--rate must be > 0, got {args.rate}")
    if not args.real_time_factor > 0:
        parser.error(f"--real-time-factor must be > 0, got {args.real_time_factor}")
    if args.live is not None and not 0 <= args.live <= 65535:
        parser.error(f"--live PORT must lie in 0..65535, got {args.live}")
    if args.live and not port_free(args.live):
        parser.error(f"--live {args.live}: the port is in use on 127.0.0.1 (choose another, or 0 for any free one)")
    if not args.config.is_dir():
        parser.error(f"--config {args.config}: not a folder (it holds plant.yaml, sim.yaml, controller.yaml, "
                     f"trainer.yaml; the defaults are in {REPO / 'config'})")
    if not args.timeout >= 0:
        parser.error(f"--timeout must be >= 0 (0 = never), got {args.timeout}")
    if not args.namespace.startswith("/"):
        args.namespace = "/" + args.namespace
    if not NAMESPACE.match(args.namespace):
        parser.error(f"--namespace {args.namespace!r} is not a ROS namespace (/name/name, letters, digits, _)")
    return args


def namespace_lock(namespace: str):
    """An exclusive lock on (ROS domain, namespace) on this host, held while this launcher lives (released by the
    OS at any exit, SIGKILL included; the nodes do not inherit it); None when another run holds it. Exact for
    runs on one host, where discovery can take longer than DISCOVERY_SECONDS on a loaded machine."""
    import fcntl
    import tempfile

    name = f"packcool-domain{os.environ.get('ROS_DOMAIN_ID', '0')}{namespace.replace('/', '_')}.lock"
    handle = open(Path(tempfile.gettempdir()) / name, "a")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        return None
    return handle


def port_free(port: int) -> bool:
    """Whether a TCP server could bind 127.0.0.1:port now (checked before any node starts)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def given_controller_options(args: argparse.Namespace) -> dict[str, object]:
    """The controller options given as flags (ControllerOptions' fields), as the node's parameters."""
    from packcool_controller.options import ControllerOptions

    return {item.name: getattr(args, item.name) for item in ControllerOptions.fields()
            if getattr(args, item.name) is not None}


def fail_config(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", DEFAULT_DOMAIN_ID)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from packcool_sim.config import ConfigError, load_plant, read_parameters

    node_files = {"sim": "sim.yaml", "controller": "controller.yaml", "trainer": "trainer.yaml"}
    try:
        params = load_plant(args.config / "plant.yaml")
        for name, file in node_files.items():
            if (args.config / file).exists():
                read_parameters(args.config / file)
        overridden = flag_overrides(args, read_parameters(args.config / "sim.yaml") if (args.config / "sim.yaml").exists()
                                    else {}, read_parameters(args.config / "trainer.yaml")
                                    if (args.config / "trainer.yaml").exists() else {})
    except ConfigError as error:
        return fail_config(str(error))
    for note in overridden:
        print(f"note: {note}", file=sys.stderr)
    if args.train and args.resume and args.train_out is None:
        return fail_config("--resume continues from TRAIN_OUT/checkpoint.pt: give --train-out DIR")
    if args.train and args.resume and not (args.train_out / "checkpoint.pt").is_file():
        return fail_config(f"--resume continues from TRAIN_OUT/checkpoint.pt: there is none in {args.train_out}")
    if args.checkpoint and not args.train:   # checked before any node starts: no run folder for a bad one
        from packcool_controller.checkpoint import POLICY_ALGORITHMS, CheckpointError, load_for_policy

        if args.policy not in POLICY_ALGORITHMS:
            return fail_config(f"--checkpoint is for the learned policies ({', '.join(POLICY_ALGORITHMS)}); "
                               f"--policy {args.policy} takes none")
        try:
            load_for_policy(args.checkpoint, args.policy)
        except CheckpointError as error:
            return fail_config(str(error))

    from packcool_sim.authenticity import RUN_KEY_ENV, RunKey, write_key_file

    label = f"train-{args.train}" if args.train else args.policy
    key = RunKey.generate()
    try:    # before any node starts: an --out that cannot be written is refused here
        run_dir = args.out / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{label}"
        suffix = 1
        while run_dir.exists():
            run_dir = args.out / f"{datetime.now().strftime('%Y%m%d-%H%M%S')}-{label}-{suffix}"
            suffix += 1
        (run_dir / "config").mkdir(parents=True)
        for file in ["plant.yaml", *node_files.values()]:
            if (args.config / file).exists():
                shutil.copy(args.config / file, run_dir / "config" / file)
        (run_dir / "config" / "command_line.json").write_text(json.dumps(vars(args), default=str, indent=2))
        write_key_file(key, run_dir)
    except OSError as error:
        return fail_config(f"--out {args.out}: cannot write the run folder there: {error.strerror or error}")
    os.environ[RUN_KEY_ENV] = key.hex()      # the nodes inherit it: never on a topic or a command line
    return SystemLauncher(args, params, run_dir, key).run()


def flag_overrides(args: argparse.Namespace, sim_file: dict, trainer_file: dict) -> list[str]:
    """Fill --mode from sim.yaml when not given; one note per YAML value that a launcher flag overrides."""
    notes = []
    if args.mode is None:
        args.mode = sim_file.get("mode", "lockstep")
    elif "mode" in sim_file and sim_file["mode"] != args.mode:
        notes.append(f"--mode {args.mode} overrides mode: {sim_file['mode']} of {args.config / 'sim.yaml'}")
    if args.train:
        for name, value in (("algorithm", args.train), ("steps", args.train_steps)):
            if name in trainer_file and trainer_file[name] != value:
                flag = "--train" if name == "algorithm" else "--train-steps"
                notes.append(f"{flag} {value} overrides {name}: {trainer_file[name]} of {args.config / 'trainer.yaml'}")
    return notes


class SystemLauncher:
    """Starts the node processes, follows the episodes over ROS, writes the run folder, shuts down."""

    def __init__(self, args: argparse.Namespace, params, run_dir: Path, key) -> None:
        from packcool_ros.processes import NodeProcesses

        self.args, self.params, self.run_dir, self.key = args, params, run_dir, key
        self.nodes = NodeProcesses(run_dir, cwd=REPO)
        self.run_id = f"{run_dir.name}-{os.getpid()}"     # in every EpisodeSummary of this run's sim
        self.episodes: dict[int, dict] = {}                # episode -> its summary.json entry, written as they come
        self.forged = 0                                    # summaries with this run_id not signed with its key
        self.refused = False                               # another run holds the namespace: nothing started
        self.output_failed = False                         # summary.json could not be written: said once
        self.training_dir = args.train_out or run_dir / "training"
        self.reported: set[str] = set()                    # nodes whose failure was already printed
        self.stopping = False                              # shutting down: a further signal is only noted
        self.stop_signal: int | None = None                # SIGINT, SIGTERM or SIGHUP received: stop the run

    def on_signal(self, signum: int, _frame) -> None:
        """The first stop signal ends following (the loops check it every 0.1 s at most; raising from the
        handler could land inside rclpy's own code); later ones are noted while the shutdown runs."""
        if self.stopping or self.stop_signal is not None:
            print(f"{signal.Signals(signum).name}: already shutting down", file=sys.stderr, flush=True)
            return
        self.stop_signal = signum

    def node_command(self, module: str, node_file: str | None, overrides: dict[str, object]) -> list[str]:
        from packcool_ros.processes import node_command

        return node_command(module, self.args.namespace, self.run_dir / "config", node_file, overrides)

    def subscribed(self, node, topic: str, names: list[str]) -> bool:
        """Whether each of the run's nodes ``names`` subscribes to ``topic`` (by name: another process's
        subscription on the same topic does not count)."""
        present = {info.node_name for info in node.get_subscriptions_info_by_topic(topic)
                   if info.node_namespace.rstrip("/") == self.args.namespace.rstrip("/")}
        return set(names) <= present

    def launch(self, node, rclpy) -> None:
        """Start the nodes so that the bag misses nothing: recorder, then the sim (which publishes its first
        state only once every state listener is matched), then the controller, which listens for states
        only once the recorder and the sim are matched to its commands; for training, the trainer before
        the sim (it resets the episodes itself)."""
        args = self.args
        # the controller/trainer, the recorder, the live view
        listeners = ["trainer" if args.train else "controller"] + ([] if args.no_record else ["recorder"]) + (
            [] if args.live is None else ["live"])
        sim = {"episodes": 0 if args.train else args.episodes, "seed": args.seed, "mode": args.mode,
               "plant_model": args.plant, "run_id": self.run_id, "wait_for_nodes": ",".join(listeners),
               "real_time_factor": float(args.real_time_factor)}
        if args.rate is not None:
            sim["rate"] = float(args.rate)
        if args.train:
            sim["start_next_episode"] = False   # the trainer resets every episode (asking for its command timeout)
        else:
            sim["startup_grace"] = STARTUP_SECONDS   # the controller starts after the sim (loading, compiling)
            if args.policy == "mpc" and args.mode == "lockstep":
                sim["command_timeout"] = 10.0    # a re-plan takes 0.1-0.5 s on a loaded 2-core machine
        if not args.no_record:
            self.nodes.start("recorder", self.node_command("packcool_bag.recorder_node", None,
                                                           {"bag_path": str(self.run_dir / "bag")}))
        if args.live is not None:
            self.nodes.start("live", self.node_command("packcool_bag.live_node", None, {"port": args.live}))
            if args.live:
                print(f"live view: ws://127.0.0.1:{args.live} (Foxglove: Open connection, Foxglove WebSocket; "
                      f"layout {REPO / 'config' / 'foxglove_layout.json'})", flush=True)
        if args.train:
            self.nodes.start("trainer", self.node_command("packcool_trainer.trainer_node", "trainer.yaml", {
                "algorithm": args.train, "steps": args.train_steps, "out": str(self.training_dir.resolve()),
                "resume": bool(args.resume)}))
            deadline = time.monotonic() + STARTUP_SECONDS
            while not self.subscribed(node, f"{args.namespace}/state", listeners) and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.05)       # so that the bag holds the very first state
                if self.nodes.failed() is not None or self.stop_signal is not None:
                    return
            if self.stop_signal is None:
                self.nodes.start("sim", self.node_command("packcool_sim.sim_node", "sim.yaml", sim))
            return
        self.nodes.start("sim", self.node_command("packcool_sim.sim_node", "sim.yaml", sim))
        # waits for the recorder and the sim: the parameters that restart a hand-started controller without a gap
        controller = {"policy": args.policy, "wait_for_command_nodes": "sim" if args.no_record else "recorder,sim"}
        if args.policy == "mpc":     # realtime: re-plans in the background, each state answered from the plan
            controller["mpc_asynchronous"] = args.mode == "realtime"
        controller.update(given_controller_options(args))
        if args.checkpoint:
            controller["checkpoint"] = str(Path(args.checkpoint).resolve())
        self.nodes.start("controller", self.node_command("packcool_controller.controller_node", "controller.yaml",
                                                         controller))

    def report_failure(self, name: str) -> int:
        """Print a node's own `error:` line (else its exit code) once; 2 for a configuration error, else 1."""
        process = self.nodes.running[name]
        self.reported.add(name)
        line = self.nodes.error_line(name)
        if line is not None:
            print(line if line.startswith("error:") else f"error: {line.partition(':')[2].strip()}", file=sys.stderr)
        else:
            print(f"error: node '{name}' exited with code {process.returncode}; see {self.run_dir / (name + '.log')}",
                  file=sys.stderr)
        return 2 if process.returncode == 2 else 1

    def follow(self) -> int:
        """Spin a listener until every episode has been summarised, a node dies or the user stops."""
        import rclpy
        from packcool_msgs.msg import EpisodeSummary
        from rclpy.signals import SignalHandlerOptions

        from packcool_ros.ros_common import EPISODE_QOS, NODE_OPTIONS

        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)     # this launcher handles the signals
        node = rclpy.create_node("run_system", namespace=self.args.namespace, **NODE_OPTIONS)
        node.create_subscription(EpisodeSummary, "episode", self.on_summary, EPISODE_QOS)
        self.lock = namespace_lock(self.args.namespace)
        occupied = ["the namespace's lock is held by another run_system.py on this host"] if self.lock is None \
            else [f"nodes {', '.join(self.namespace_in_use(node, rclpy))}"]
        occupied = [] if occupied == ["nodes "] else occupied
        if occupied:
            self.refused = True
            print(f"error: another packcool system runs in namespace {self.args.namespace} on ROS domain "
                  f"{os.environ['ROS_DOMAIN_ID']} ({occupied[0]}); stop it, or give this run its own "
                  f"--namespace or ROS_DOMAIN_ID", file=sys.stderr)
            node.destroy_node()
            rclpy.try_shutdown()
            return 2
        code = 0
        start, launched = time.monotonic(), time.time()
        try:
            self.launch(node, rclpy)
            wanted = self.args.episodes if not self.args.train else None
            while True:
                if self.stop_signal is not None:
                    print(f"{signal.Signals(self.stop_signal).name}: shutting down", file=sys.stderr, flush=True)
                    code = 128 + self.stop_signal
                    break
                rclpy.spin_once(node, timeout_sec=0.1)
                if wanted is not None and len(self.episodes) >= wanted:
                    break
                dead = self.nodes.failed()
                if dead is not None:
                    if self.args.train and dead == "trainer" and self.nodes.running[dead].returncode == 0:
                        if self.trained_since(launched):
                            break
                        # a trainer stopped by a signal also exits 0: its run is not done
                        print(f"error: the trainer stopped before its last step (no final.pt written by this run); "
                              f"continue it with --train {self.args.train} --resume --train-out {self.training_dir}",
                              file=sys.stderr)
                        code = 1
                        break
                    code = self.report_failure(dead)
                    break
                if self.args.timeout and time.monotonic() - start > self.args.timeout:
                    print(f"error: timed out after {self.args.timeout} s", file=sys.stderr)
                    code = 1
                    break
        finally:
            self.stopping = True
            node.destroy_node()
            rclpy.try_shutdown()
        return code

    def trained_since(self, wall_time: float) -> bool:
        """Whether the trainer wrote its final.pt after ``wall_time`` (this run finished its training)."""
        final = self.training_dir / "final.pt"
        return final.exists() and final.stat().st_mtime >= wall_time - 1.0

    def namespace_in_use(self, node, rclpy) -> list[str]:
        """The packcool nodes of another run in this namespace, after DISCOVERY_SECONDS of listening."""
        deadline = time.monotonic() + DISCOVERY_SECONDS
        while time.monotonic() < deadline and self.stop_signal is None:
            rclpy.spin_once(node, timeout_sec=0.05)
        namespace = self.args.namespace
        return sorted(f"{space.rstrip('/')}/{name}" for name, space in node.get_node_names_and_namespaces()
                      if space == namespace and name in NODE_NAMES)

    def on_summary(self, message) -> None:
        """Take a summary of this run's own sim: its run_id and, the proof, its authenticator (run key)."""
        if message.run_id != self.run_id:
            return  # another run's sim on this domain and namespace
        if not self.key.summary_is_authentic(message):
            self.forged += 1
            if self.forged <= FORGED_LINES:
                print(f"warning: forged episode summary ignored (episode {message.episode}, cumulative reward "
                      f"{message.cumulative_reward:.3f}, policy {message.policy!r}: not signed with this run's key)"
                      + ("; further ones are only counted" if self.forged == FORGED_LINES else ""),
                      file=sys.stderr, flush=True)
            return
        if message.episode in self.episodes:
            return
        self.episodes[message.episode] = {
            "episode": message.episode, "seed": message.seed, "steps": message.steps,
            "cumulative_reward": message.cumulative_reward, "u_min": message.u_min, "u_max": message.u_max,
            "u_mean": message.u_mean, "sigma_mean": message.sigma_mean,
            "rejected_commands": message.rejected_commands, "fail_safe_steps": message.fail_safe_steps,
            "terminated": message.terminated, "truncated": message.truncated, "policy": message.policy,
            "controllers": list(message.controllers)}
        print(f"episode {message.episode} (seed {message.seed}): cumulative reward "
              f"{message.cumulative_reward:.3f} over {message.steps} steps, "
              f"u in [{message.u_min:.2f}, {message.u_max:.2f}], {message.rejected_commands} rejected "
              f"commands, {message.fail_safe_steps} fail-safe steps, "
              f"commanded by {', '.join(message.controllers) or '-'}", flush=True)
        self.write_summary()

    def write_summary(self, extra: dict | None = None) -> None:
        """summary.json with the episodes so far (replaced atomically); a failure is said once, in one line."""
        summary = {"policy": self.args.train and f"train-{self.args.train}" or self.args.policy,
                   "mode": self.args.mode, "seed": self.args.seed,
                   "episodes": [self.episodes[number] for number in sorted(self.episodes)],
                   "forged_summaries": self.forged,
                   "bag": None if self.args.no_record else str(self.run_dir / "bag"), **(extra or {})}
        path = self.run_dir / "summary.json"
        try:
            partial = path.with_suffix(".json.partial")
            partial.write_text(json.dumps(summary, indent=2))
            partial.replace(path)
        except OSError as error:
            partial.unlink(missing_ok=True)
            if not self.output_failed:
                self.output_failed = True
                print(f"error: cannot write {path}: {error.strerror or error}", file=sys.stderr, flush=True)

    def shutdown(self) -> int:
        """SIGINT every node (recorder last, so it records to the end), wait, escalate if needed."""
        code = 0
        for name, (returncode, killed) in self.nodes.stop_all(["sim", "controller", "trainer", "recorder"]).items():
            if name in self.reported:
                continue
            if killed or returncode not in (0, -signal.SIGINT):
                print(f"error: node '{name}' exited with code {returncode}{' (killed after 20 s)' if killed else ''}; "
                      f"see {self.run_dir / (name + '.log')}", file=sys.stderr)
                code = 1
        return code

    def write_outputs(self) -> None:
        """The trajectory figures of the first --figures episodes, from the bag; summary.json once more."""
        figures, skipped = self.draw_figures()
        for number, path in figures.items():
            self.episodes[number]["figure"] = str(path)
        self.write_summary({"skipped_states": skipped})

    def draw_figures(self) -> tuple[dict[int, Path], dict[str, int]]:
        """Read the bag only as far as the episodes to draw (memory and time stay those of a few episodes);
        states the reader cannot use (malformed, or not signed with the run's key) are skipped and counted."""
        wanted = {number for number in self.episodes if number < self.args.figures}
        bag = self.run_dir / "bag"
        if self.args.no_record or not wanted or not (bag / "metadata.yaml").exists():
            return {}, {}
        if self.stop_signal is not None:
            print(f"figures skipped (stopped by a signal): packcool-bag plot {bag}", file=sys.stderr)
            return {}, {}
        from packcool_bag.reader import BagError, SkipCounts, read_episodes
        from packcool_sim.plotting import save_figure, trajectory_figure

        written: dict[int, Path] = {}
        counts = SkipCounts()
        try:
            for episode in read_episodes(bag, topic=f"{self.args.namespace}/state", skipped=counts, key=self.key):
                summary = self.episodes.get(episode.episode)
                if episode.episode in wanted and not episode.partial and summary is not None:
                    figure = trajectory_figure(episode.t, episode.x, episode.sigma, episode.u, episode.w,
                                               title=f"{summary['policy'] or self.args.policy}, episode "
                                                     f"{episode.episode}: cumulative reward "
                                                     f"{summary['cumulative_reward']:.2f}")
                    written[episode.episode] = save_figure(figure, self.run_dir /
                                                           f"trajectory_episode{episode.episode}.png")
                if wanted <= set(written):
                    break
        except BagError as error:
            print(f"could not read the bag back for the figures: {error}", file=sys.stderr)
        except OSError as error:
            print(f"error: cannot write the figures in {self.run_dir}: {error.strerror or error}", file=sys.stderr)
        for line in counts.lines():
            print(f"bag: {line}", file=sys.stderr)
        return written, {"malformed": counts.malformed, "unauthenticated": counts.unauthenticated}

    def run(self) -> int:
        for signum in STOP_SIGNALS:
            signal.signal(signum, self.on_signal)
        code = self.follow()
        self.stopping = True
        shutdown_code = self.shutdown()
        if self.refused:
            shutil.rmtree(self.run_dir, ignore_errors=True)
            return code
        self.write_outputs()
        code = code or shutdown_code
        if not self.args.no_record and (self.episodes or code == 0):   # a run that failed at start-up recorded nothing
            print(f"bag: {self.run_dir / 'bag'}")
        if self.args.train and (self.training_dir / "final.pt").exists():
            print(f"trained checkpoint: {self.training_dir / 'final.pt'} "
                  f"(run it: python run_system.py --policy {self.args.train} --checkpoint {self.training_dir / 'final.pt'})")
        print(f"run folder: {self.run_dir}" + (" (the nodes' logs)" if code and not self.episodes else ""))
        return code


if __name__ == "__main__":
    use_project_python()
    from packcool_sim.cli import quiet_broken_pipe

    sys.exit(quiet_broken_pipe(main)())
