"""ROS system benchmark (prints figures; not a test): closed-loop speed and timing across processes.

    python benchmarks/bench_system.py [--lockstep-steps 10000] [--realtime-seconds 10] [--parts training ...]

1. lockstep: sim + PI controller + recorder as separate processes; steps/s over the run (from the
   sim's total_steps in its once-a-second /diagnostics, after the first episode) and the state-to-command
   latency the sim measures (state published -> its command received), p50 / p99 from its /diagnostics.
2. training over ROS: the trainer node (PPO, lockstep, resets every episode) with 1 and with 4 sims,
   each sim with its recorder, as run_system.py --train runs it, 4 sims with one recorder for
   all (its ``namespaces``), and those 4 sims in one process (the sim node's ``namespaces``); steps/s of each
   update after the
   first (progress.csv: collection and update together), median, and the CPU time (user + system, from
   /proc) each kind of node spent per step over those updates: where the work goes. Other load on the
   machine moves it too (session 30: 4 sims' CPU per step 320 us idle, 705 us beside a 2-process training
   run), so compare runs of the same minutes only.
3. realtime at 100 Hz and 1 kHz (rate x real-time factor): steps done against steps expected over
   the interval between two diagnostics messages; how many steps the sim did late (a late timer
   tick catches up) and dropped (more than 10 steps behind).
This process listens only to low-rate topics, so it adds no load at the step rate. First, the DDS floor of
the same minutes (benchmarks/bench_dds.py: two bare processes answering each other with the loop's messages,
with and without a recorder-like listener), which the lockstep loop cannot beat.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_dds import measure as dds_floor

from packcool_ros.processes import NodeProcesses, node_command
from packcool_sim.cli import quiet_broken_pipe

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config"


PARTS = ("dds", "lockstep", "training", "realtime")
PROFILE: list[Path] = []     # --profile DIR: each node runs under cProfile, its statistics in DIR/<module>.prof
SLICED: dict[str, float] = {}   # --scheduler-slice S: the loop nodes' scheduler_slice parameter
LOOP_NODES = ("packcool_sim.sim_node", "packcool_controller.controller_node", "packcool_trainer.trainer_node")


def node(module: str, namespace: str, node_file: str | None, **parameters: object) -> list[str]:
    if module in LOOP_NODES:
        parameters = SLICED | parameters
    command = node_command(module, namespace, CONFIG, node_file, parameters)
    if PROFILE:
        command[1:1] = ["-m", "cProfile", "-o", str(PROFILE[0] / f"{namespace.strip('/').replace('/', '_')}-{module}.prof")]
    return command


def spin_for(executor, seconds: float, until=lambda: False) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and not until():
        executor.spin_once(timeout_sec=0.05)


class SimWatcher:
    """Follows one sim through its low-rate topics only (episode summaries, /diagnostics), so that
    the benchmark adds no load at the step rate."""

    def __init__(self, ros_node, namespace: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from packcool_msgs.msg import EpisodeSummary

        from packcool_ros.ros_common import DIAGNOSTICS_QOS, EPISODE_QOS

        self.namespace, self.ros_node = namespace, ros_node
        self.summaries: list[tuple[float, int]] = []            # (arrival, episode)
        self.diagnostics: list[tuple[float, dict[str, str]]] = []  # (arrival, values)
        self.subscriptions = [
            ros_node.create_subscription(EpisodeSummary, f"{namespace}/episode", self.on_summary, EPISODE_QOS),
            ros_node.create_subscription(DiagnosticArray, "/diagnostics", self.on_diagnostics, DIAGNOSTICS_QOS)]

    def on_summary(self, message) -> None:
        self.summaries.append((time.perf_counter(), message.episode))

    def on_diagnostics(self, message) -> None:
        for status in message.status:
            if status.name == f"{self.namespace}/sim":
                self.diagnostics.append((time.perf_counter(), {kv.key: kv.value for kv in status.values}))

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.ros_node.destroy_subscription(subscription)


def lockstep(executor, ros_node, logs: Path, steps: int) -> dict[str, float]:
    namespace = "/bench_lockstep"
    episodes = max(2, int(np.ceil(steps / 1000)) + 1)
    watcher = SimWatcher(ros_node, namespace)
    group = NodeProcesses(logs, cwd=REPO)
    group.start("recorder", node("packcool_bag.recorder_node", namespace, None, bag_path=str(logs / "bag")))
    group.start("controller", node("packcool_controller.controller_node", namespace, "controller.yaml", policy="pi"))
    group.start("sim", node("packcool_sim.sim_node", namespace, "sim.yaml", mode="lockstep", episodes=episodes,
                            wait_for_subscribers=2))
    spin_for(executor, 600, until=lambda: len(watcher.summaries) >= episodes)
    first_diagnostics = len(watcher.diagnostics)
    spin_for(executor, 3.0, until=lambda: len(watcher.diagnostics) > first_diagnostics)
    group.stop_all()
    watcher.close()
    # Timed by the sim's own once-a-second diagnostics (its total_steps as they arrive, live): the episode summaries
    # are latched, and a watcher matched late got them in one burst (once "5000 steps in 0.16 s").
    total = episodes * 1000
    running = [(arrival, int(values["total_steps"])) for arrival, values in watcher.diagnostics
               if 1000 <= int(values["total_steps"]) < total]       # past the warm-up episode, before the end
    if len(running) < 2 or running[-1][1] == running[0][1]:
        raise SystemExit(f"lockstep: {len(running)} diagnostics of the sim within its run, two are needed to time it; "
                         "give more --lockstep-steps")
    (start, first), (end, last) = running[0], running[-1]
    values = watcher.diagnostics[-1][1]
    return {"steps": last - first, "seconds": end - start, "steps_per_s": (last - first) / (end - start),
            "latency_p50_ms": float(values["command_latency_p50_ms"]),
            "latency_p99_ms": float(values["command_latency_p99_ms"])}


def training(logs: Path, sims: int, steps: int, one_recorder: bool = False, one_process: bool = False) -> dict[str, float]:
    """``one_recorder``: one recorder for all the sims (its ``namespaces``), else one beside each; ``one_process``:
    the sims in one process (the sim node's ``namespaces``), else a process each."""
    import csv

    tag = f"{sims}{'r' if one_recorder else ''}{'p' if one_process else ''}"
    base = f"/bench_train{tag}"
    namespaces = [f"{base}/sim{index}" for index in range(sims)]
    out = logs / f"training{tag}"
    group = NodeProcesses(logs, cwd=REPO)
    if one_recorder:
        group.start(f"recorder_train{tag}", node("packcool_bag.recorder_node", base, None,
                                                 bag_path=str(logs / f"bag_train{tag}"),
                                                 namespaces=[f"sim{index}" for index in range(sims)]))
    for index, namespace in enumerate([] if one_recorder else namespaces):
        group.start(f"recorder_train{sims}_{index}", node("packcool_bag.recorder_node", namespace, None,
                                                          bag_path=str(logs / f"bag_train{sims}_{index}")))
    group.start(f"trainer{tag}", node("packcool_trainer.trainer_node", base, "trainer.yaml", algorithm="ppo",
                                       steps=steps, out=str(out), sims=namespaces, validation=False,
                                       tensorboard=False))
    waits = f"{base}/recorder" if one_recorder else "recorder"
    if one_process:
        group.start(f"sim_train{tag}", node("packcool_sim.sim_node", base, "sim.yaml", episodes=0,
                                            start_next_episode=False, wait_for_nodes=waits,
                                            namespaces=[f"sim{index}" for index in range(sims)]))
    for index, namespace in enumerate([] if one_process else namespaces):
        group.start(f"sim_train{sims}_{index}", node("packcool_sim.sim_node", namespace, "sim.yaml", episodes=0,
                                                     start_next_episode=False, wait_for_nodes=waits))
    trainer = group.running[f"trainer{tag}"]
    samples: list[tuple[int, dict[str, float]]] = []     # (progress rows written, CPU seconds per process) at each row
    try:
        deadline = time.monotonic() + 900
        while trainer.poll() is None and time.monotonic() < deadline:
            rows = progress_rows(out / "progress.csv")
            if rows and (not samples or rows != samples[-1][0]):
                samples.append((rows, {name: cpu_seconds(process.pid) for name, process in group.running.items()}))
            time.sleep(0.02)
        if trainer.poll() is None:
            raise SystemExit(f"trainer with {sims} sim(s) did not finish within 900 s")
    finally:
        group.stop_all()
    if trainer.returncode != 0:
        raise SystemExit(f"trainer with {sims} sim(s) failed: {group.log(f'trainer{tag}')[-2000:]}")
    with (out / "progress.csv").open() as file:
        table = list(csv.DictReader(file))
    rates = [float(row["steps_per_second"]) for row in table][1:]
    if not rates:
        raise SystemExit(f"training with {sims} sim(s): one update only; give more --training-steps")
    result = {"sims": sims, "updates": len(rates), "steps_per_s": float(np.median(rates)),
              "min": min(rates), "max": max(rates)}
    if len(samples) >= 2:          # CPU per step between the first update's row and the last row seen alive
        (first_rows, first), (last_rows, last) = samples[0], samples[-1]
        steps = int(table[last_rows - 1]["timesteps"]) - int(table[first_rows - 1]["timesteps"])
        for role in ("trainer", "sim", "recorder"):
            names = [name for name in last if name.startswith(role)]
            result[f"cpu_us_{role}"] = 1e6 * sum(last[name] - first[name] for name in names) / steps
        result["cpu_us"] = sum(result[f"cpu_us_{role}"] for role in ("trainer", "sim", "recorder"))
    return result


def progress_rows(path: Path) -> int:
    """Rows (updates) written to a progress.csv so far (0 before it exists)."""
    try:
        return max(0, path.read_bytes().count(b"\n") - 1)
    except FileNotFoundError:
        return 0


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a live process and its reaped children, from /proc (0 where it is gone): the work
    a node does, which other load on the machine still moves (cache and scheduler contention)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return 0.0
    return sum(int(value) for value in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def realtime(executor, ros_node, logs: Path, rate: float, seconds: float) -> dict[str, float]:
    namespace = f"/bench_rt{int(rate)}"
    watcher = SimWatcher(ros_node, namespace)
    group = NodeProcesses(logs, cwd=REPO)
    group.start("controller_rt", node("packcool_controller.controller_node", namespace, "controller.yaml", policy="pi"))
    episodes = int(np.ceil(rate * (seconds + 10) / 1000)) + 1
    group.start("sim_rt", node("packcool_sim.sim_node", namespace, "sim.yaml", mode="realtime", rate=float(rate),
                               episodes=episodes, wait_for_subscribers=1))
    spin_for(executor, 60, until=lambda: any(int(v["total_steps"]) > rate for _, v in watcher.diagnostics))
    begin = len(watcher.diagnostics) - 1
    spin_for(executor, seconds + 1.5, until=lambda: watcher.diagnostics[-1][0] - watcher.diagnostics[begin][0] >= seconds)
    group.stop_all()
    watcher.close()
    (t0, v0), (t1, v1) = watcher.diagnostics[begin], watcher.diagnostics[-1]
    expected, done = rate * (t1 - t0), int(v1["total_steps"]) - int(v0["total_steps"])
    return {"rate": rate, "seconds": t1 - t0, "expected": expected, "done": done,
            "missed_pct": 100.0 * max(0.0, expected - done) / expected,
            "late": int(v1["late_steps"]) - int(v0["late_steps"]),
            "dropped": int(v1["missed_steps"]) - int(v0["missed_steps"])}


@quiet_broken_pipe
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lockstep-steps", type=int, default=10000, help="sim + PI + recorder steps (>= 3000)")
    parser.add_argument("--realtime-seconds", type=float, default=10.0)
    parser.add_argument("--dds-round-trips", type=int, default=5000, help="the DDS floor's round trips; 0: none")
    parser.add_argument("--training-steps", type=int, default=20480, help="per trainer run; 0: no training runs")
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to run (default: all)")
    parser.add_argument("--logs", type=Path, help="keep the node logs and the bag in this folder")
    parser.add_argument("--profile", type=Path, help="run each node under cProfile; its statistics go to this folder "
                        "(read them with python -m pstats)")
    parser.add_argument("--scheduler-slice", type=float, metavar="SECONDS",
                        help="the sim's, the controller's and the trainer's scheduler_slice parameter (default: "
                             "theirs, 0.1 ms; 0: the kernel's default slice, as before session 32)")
    args = parser.parse_args()
    if args.scheduler_slice is not None:
        if not 0.0 <= args.scheduler_slice <= 0.1:
            parser.error("--scheduler-slice must be in [0, 0.1] seconds")
        SLICED["scheduler_slice"] = args.scheduler_slice
    if args.dds_round_trips < 0 or 0 < args.dds_round_trips < 10:
        parser.error("--dds-round-trips must be 0 (none) or >= 10")
    if args.lockstep_steps < 3000:
        parser.error("--lockstep-steps must be >= 3000 (timed by the sim's once-a-second diagnostics)")
    if args.training_steps < 0 or 0 < args.training_steps < 3072:
        parser.error("--training-steps must be 0 (none) or >= 3072 (three updates: the first is not counted)")
    if not args.realtime_seconds >= 2.0:
        parser.error("--realtime-seconds must be >= 2")
    if args.profile:
        args.profile.mkdir(parents=True, exist_ok=True)
        PROFILE.append(args.profile.resolve())
    os.environ.setdefault("ROS_DOMAIN_ID", "43")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from packcool_ros.ros_common import NODE_OPTIONS

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)   # Ctrl-C: Python's KeyboardInterrupt
    ros_node = rclpy.create_node("bench_system", **NODE_OPTIONS)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(ros_node)
    with tempfile.TemporaryDirectory() as folder:
        logs = args.logs or Path(folder)
        logs.mkdir(parents=True, exist_ok=True)
        for listeners in (0, 1) if args.dds_round_trips and "dds" in args.parts else ():
            dds_floor(args.dds_round_trips, listeners)
        if "lockstep" in args.parts:
            result = lockstep(executor, ros_node, logs, args.lockstep_steps)
            print(f"lockstep, sim + PI controller + recorder: {result['steps']} steps in {result['seconds']:.2f} s (by "
                  "its diagnostics) = "
                  f"{result['steps_per_s']:.0f} steps/s; state-to-command latency p50 {result['latency_p50_ms']:.2f} "
                  f"ms, p99 {result['latency_p99_ms']:.2f} ms", flush=True)
        runs = ((1, False, False), (4, False, False), (4, True, False), (4, True, True))
        for sims, one_recorder, one_process in runs if args.training_steps and "training" in args.parts else ():
            result = training(logs, sims, args.training_steps, one_recorder, one_process)
            recorders = ("in one process " if one_process else "") + ("+ one recorder" if one_recorder else
                                                                       "+ recorder(s)")
            cpu = (f"; CPU per step: trainer {result['cpu_us_trainer']:.0f} us, sims {result['cpu_us_sim']:.0f}, "
                   f"recorders {result['cpu_us_recorder']:.0f}, all {result['cpu_us']:.0f} us"
                   if "cpu_us" in result else "")
            print(f"training over ROS (PPO), {sims} sim(s) {recorders}: {result['steps_per_s']:.0f} steps/s median "
                  f"over {result['updates']} updates after the first ({result['min']:.0f}-{result['max']:.0f}){cpu}",
                  flush=True)
        for rate in (100.0, 1000.0) if "realtime" in args.parts else ():
            result = realtime(executor, ros_node, logs, rate, args.realtime_seconds)
            print(f"realtime {rate:.0f} Hz: {result['done']} of {result['expected']:.0f} expected steps in "
                  f"{result['seconds']:.1f} s, missed {result['missed_pct']:.2f}% "
                  f"({result['late']} steps caught up late, {result['dropped']} dropped)", flush=True)
    ros_node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
