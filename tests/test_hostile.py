"""Hostile traffic, full disks, unwritable paths, long runs, a second run in the namespace (issue 26):
run_system.py never crashes, and its record is never lost or falsified."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ros_util import REPO, config_with_scaled_watchdog

from packcool_bag.cli import main as bag_main
from packcool_bag.recover import recover
from packcool_controller.classical import PIPolicy
from packcool_controller.evaluate import evaluate_policy
from packcool_sim.plant import PlantParameters, sample_coefficients

INTRUDERS = 2                  # processes, each at COMMAND_RATE commands/s
COMMAND_RATE = 6000.0
MIN_TOTAL_RATE = 10000.0       # what the intruders together must reach for the test to count
STATE_RATE = 500.0             # forged states per second and intruder
SIGINT_ATTEMPTS = 5           # SIGINTs to a flooded realtime sim
RUN_TOPIC_RATE = 10000.0       # commands/s of an intruder on the run's own command topic (limits: docs/system.md)


def one_error_line(stderr: str) -> str:
    """The single `error:` line among stderr's lines (notes and warnings aside), and no traceback."""
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, stderr
    return errors[0]


def clean_rewards(seeds: list[int]) -> list[float]:
    params = PlantParameters()
    coefficients = np.stack([sample_coefficients(np.random.default_rng(seed), params) for seed in seeds])
    return evaluate_policy(PIPolicy(params.dt), coefficients, params).per_ic.tolist()


def stop(process: subprocess.Popen) -> str:
    """SIGINT to a helper process of this test and its output (SIGKILL if it does not end)."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.communicate(timeout=60)[0]
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()[0]


def intruders(namespace: str, count: int, command_rate: float, state_rate: float,
              target: str) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, str(Path(__file__).with_name("ros_intruder.py")), namespace,
                              str(command_rate), str(state_rate), target], stdout=subprocess.PIPE, text=True, cwd=REPO)
            for _ in range(count)]


@pytest.mark.ros
def test_intruders_change_no_episode_and_cannot_falsify_the_record(tmp_path):
    """Two intruders on the run's namespace: >= 10k commands/s together on cooling_command (copying the
    controller's id: valid sigmas for the current and the next step, NaN, inf, a stale step), forged states
    of wrong shapes and new episode numbers, forged summaries with the run's run_id. Rewards and fail-safe
    steps are those of a clean run (no flood command reaches the sim: the run's commands have a topic of
    their own), summary.json holds only the sim's episodes, and every bag command reads the bag."""
    namespace = "/hostile"
    config, watchdog = config_with_scaled_watchdog(tmp_path / "config")
    print(f"sim watchdog {watchdog} s")
    processes = intruders(namespace, INTRUDERS, COMMAND_RATE, STATE_RATE, "plain")
    try:
        result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "2", "--seed", "0",
                                 "--namespace", namespace, "--out", str(tmp_path / "runs"), "--timeout", "400",
                                 "--config", str(config)], cwd=REPO, capture_output=True, text=True, timeout=460)
    finally:
        reports = [stop(intruder) for intruder in processes]
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    sent = [json.loads(report.strip().splitlines()[-1]) for report in reports]
    assert all(report.strip().startswith("READY") for report in reports), reports
    rate = sum(s["commands"] / s["seconds"] for s in sent)
    print(f"intruders: {rate:.0f} commands/s together, {sum(s['states'] for s in sent)} states, "
          f"{sum(s['summaries'] for s in sent)} summaries")
    assert rate >= MIN_TOTAL_RATE
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    episodes = summary["episodes"]
    assert [e["episode"] for e in episodes] == [0, 1]
    assert [e["cumulative_reward"] for e in episodes] == pytest.approx(clean_rewards([0, 1]), rel=1e-9)
    assert all(e["fail_safe_steps"] == 0 and e["rejected_commands"] == 0 for e in episodes)
    assert all(e["controllers"] == episodes[0]["controllers"] and len(e["controllers"]) == 1 for e in episodes)
    assert result.stdout.count("episode ") == 2 and "12345" not in result.stdout
    if sum(s["summaries"] for s in sent):
        assert summary["forged_summaries"] >= 1 and "forged episode summary ignored" in result.stderr
    assert summary["skipped_states"]["malformed"] > 0 and summary["skipped_states"]["unauthenticated"] > 0
    assert (run_dir / "trajectory_episode1.png").exists()
    rows_json = run_dir / "rows.json"
    for command in (["info", "--json"], ["summary", "--json"], ["plot", "--out", str(run_dir / "plots")]):
        completed = subprocess.run([str(Path(sys.executable).with_name("packcool-bag")), command[0],
                                    str(run_dir / "bag"), *command[1:]], capture_output=True, text=True, timeout=300)
        assert completed.returncode == 0 and "Traceback" not in completed.stderr, completed.stderr
        assert "malformed messages skipped" in completed.stderr
        if command[0] == "summary":
            rows_json.write_text(completed.stdout)
        if command[0] == "info":
            info = json.loads(completed.stdout)
            assert info["episodes"] == 2 and info["partial_episodes"] == 0 and info["episodes_summarised"] == 2
    rows = json.loads(rows_json.read_text())
    assert [(r["episode"], r["partial"], r["rewards_match"]) for r in rows] == [(0, False, True), (1, False, True)]
    assert [r["cumulative_reward"] for r in rows] == pytest.approx(clean_rewards([0, 1]), rel=1e-9)


@pytest.mark.ros
def test_an_intruder_on_the_run_command_topic_commands_nothing(tmp_path):
    """An intruder that finds the run's own command topic in the graph and floods it (the controller's id
    copied): every command refused (not signed with the run's key), the rewards those of a clean run. It joins
    after the run's first state and command: the first episode (under a second of lockstep on an idle machine)
    may end before its publisher has matched the sim, and did once in CI; the last of four is flooded."""
    namespace = "/hostile_topic"
    config, watchdog = config_with_scaled_watchdog(tmp_path / "config")
    print(f"sim watchdog {watchdog} s")
    processes = intruders(namespace, 1, RUN_TOPIC_RATE, 0.0, "run")
    try:
        result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "4", "--seed", "0",
                                 "--namespace", namespace, "--out", str(tmp_path / "runs"), "--timeout", "400",
                                 "--figures", "0", "--config", str(config)], cwd=REPO, capture_output=True, text=True,
                                timeout=460)
    finally:
        (report,) = [stop(intruder) for intruder in processes]
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stdout + result.stderr
    sent = json.loads(report.strip().splitlines()[-1])
    print(f"intruder on the run's topic: {sent['commands'] / sent['seconds']:.0f} commands/s")
    (run_dir,) = (tmp_path / "runs").iterdir()
    episodes = json.loads((run_dir / "summary.json").read_text())["episodes"]
    print("rejected commands per episode:", [e["rejected_commands"] for e in episodes])
    assert [e["cumulative_reward"] for e in episodes] == pytest.approx(clean_rewards([0, 1, 2, 3]), rel=1e-9)
    assert all(e["fail_safe_steps"] == 0 for e in episodes) and episodes[-1]["rejected_commands"] > 0
    assert all(len(e["controllers"]) == 1 and e["controllers"] == episodes[0]["controllers"] for e in episodes)


def limit_file_size(limit: int):
    """preexec_fn: files of at most ``limit`` bytes; writing past it fails with EFBIG (as a full disk does)."""
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.mark.ros
def test_a_full_disk_is_one_error_line_and_the_record_is_recoverable(tmp_path):
    """The bag's file can grow to 4 MiB only (a write past it fails, as on a full 4 MiB disk; the run writes ~10 MB):
    one `error:` line, no traceback, summary.json written, and what was flushed before is recoverable. The chunk cut
    by the failed write is lost; a chunk holds at most about 1 MiB (the recorder closes it past 1 MiB: ~490 states
    and their commands, on a fast machine every flush), so at least ~3 MiB, ~1,400 states, come back. With a 2 MiB
    limit that was ~1 MiB, 489 states in one clean-clone run, against the 500 asserted."""
    result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "5", "--seed", "0",
                             "--namespace", "/fulldisk", "--out", str(tmp_path / "runs"), "--timeout", "300"],
                            cwd=REPO, capture_output=True, text=True, timeout=360,
                            preexec_fn=limit_file_size(4 * 1024 * 1024))
    assert result.returncode == 1
    assert "cannot write to" in one_error_line(result.stderr)
    (run_dir,) = (tmp_path / "runs").iterdir()
    json.loads((run_dir / "summary.json").read_text())
    recovered = recover(run_dir / "bag", tmp_path / "recovered")
    assert recovered.messages > 1000 and recovered.per_topic.get("/fulldisk/state", 0) > 1000


def test_an_unwritable_out_or_bag_path_is_refused_before_any_node_starts(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--out", str(blocker / "runs")],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "--out" in one_error_line(result.stderr)
    assert result.stdout == ""                                   # no node, no run folder
    result = subprocess.run([str(Path(sys.executable).with_name("packcool-recorder")), "--ros-args",
                             "-p", f"bag_path:={blocker / 'bag'}"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "bag_path" in one_error_line(result.stderr)


@pytest.mark.ros
def test_a_second_run_in_the_namespace_is_refused_and_sigint_ends_a_long_run_quickly(tmp_path):
    """A long run (100 episodes asked); a second launcher in its namespace and domain is refused with one
    line; SIGINT then ends the first within seconds, with summary.json holding every finished episode."""
    namespace = "/busy"
    first = subprocess.Popen([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "100",
                              "--namespace", namespace, "--out", str(tmp_path / "first")], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        finished = 0
        while finished < 3:
            line = first.stdout.readline()
            assert line, "the first run ended early"
            finished += line.startswith("episode ")
        second = subprocess.run([sys.executable, "run_system.py", "--policy", "pi", "--namespace", namespace,
                                 "--out", str(tmp_path / "second")], cwd=REPO, capture_output=True, text=True,
                                timeout=120)
        assert second.returncode == 2 and "another packcool system" in one_error_line(second.stderr)
        assert not (tmp_path / "second").exists() or not any((tmp_path / "second").iterdir())
        start = time.monotonic()
        first.send_signal(signal.SIGINT)
        out, err = first.communicate(timeout=120)
        seconds = time.monotonic() - start
    finally:
        if first.poll() is None:
            first.kill()
    print(f"SIGINT after {finished}+ episodes: exited in {seconds:.1f} s")
    assert first.returncode == 128 + signal.SIGINT and "Traceback" not in err
    assert seconds < 30.0
    (run_dir,) = (tmp_path / "first").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert len(summary["episodes"]) >= 3 and all(e["steps"] == 1000 for e in summary["episodes"])
    assert not list(run_dir.glob("trajectory_episode*.png"))    # stopped by a signal: no figures drawn


@pytest.mark.ros
def test_launcher_memory_stays_flat_over_many_episodes(tmp_path):
    """The launcher keeps one summary entry per episode, no trajectories: its RSS after 4 episodes and
    after 24 differ by less than 10 MB (it grew by about 2 MB an episode when it kept every trajectory)."""
    launcher = subprocess.Popen([sys.executable, "run_system.py", "--policy", "constant", "--episodes", "24",
                                 "--namespace", "/memory", "--out", str(tmp_path), "--no-record"], cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rss = {}
    try:
        finished = 0
        while finished < 24:
            line = launcher.stdout.readline()
            assert line, launcher.stderr.read()
            finished += line.startswith("episode ")
            if finished in (4, 24) and finished not in rss:
                rss[finished] = resident_kib(launcher.pid)
        launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    print(f"launcher RSS: {rss[4] / 1024:.1f} MB after 4 episodes, {rss[24] / 1024:.1f} MB after 24")
    assert launcher.returncode == 0
    assert rss[24] - rss[4] < 10 * 1024


def resident_kib(pid: int) -> int:
    """VmRSS of a process (the launcher's python, after its re-exec into the venv) in KiB."""
    for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


# ---------------------------------------------------------------------------------------------- point 7
def test_checkpoints_without_an_actor_or_with_a_bad_grid_are_refused_before_any_node_starts(tmp_path):
    import torch

    from packcool_controller.checkpoint import PRETRAINED_DIR

    payload = torch.load(PRETRAINED_DIR / "hjbppo.pt", map_location="cpu", weights_only=True)
    no_actor, bad_grid = dict(payload, actor=None), dict(payload, grid=dict(payload["grid"], dx=-0.01))
    for name, contents, expected in (("no-actor.pt", no_actor, "has no actor"), ("grid.pt", bad_grid, "dx > 0")):
        torch.save(contents, tmp_path / name)
        result = subprocess.run([sys.executable, "run_system.py", "--policy", "hjbppo", "--checkpoint",
                                 str(tmp_path / name), "--out", str(tmp_path / "runs")], cwd=REPO,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2 and expected in one_error_line(result.stderr)
    assert not (tmp_path / "runs").exists()


def test_recover_on_random_bytes_mid_file_is_one_line_or_a_salvage(tmp_path):
    from test_bag import write_bag

    bag = tmp_path / "bag"
    write_bag(bag)
    (mcap,) = bag.glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 4096] = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    mcap.write_bytes(bytes(data))
    result = subprocess.run([str(Path(sys.executable).with_name("packcool-bag")), "recover", str(bag),
                             str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in result.stderr
    assert result.returncode == 0 and "recovered" in result.stdout or one_error_line(result.stderr)


@pytest.mark.ros
@pytest.mark.parametrize("arguments", [["--foo"], ["--ros-args", "-p", "no_such_param:=1"]])
@pytest.mark.parametrize("command", ["packcool-sim", "packcool-controller", "packcool-recorder", "packcool-trainer"])
def test_a_node_refuses_unknown_arguments_and_parameters(tmp_path, command, arguments):
    result = subprocess.run([str(Path(sys.executable).with_name(command)), *arguments], capture_output=True,
                            text=True, timeout=60, cwd=tmp_path,
                            env=dict(os.environ, ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID", "0")))
    assert result.returncode == 2
    assert ("--foo" if arguments == ["--foo"] else "no_such_param") in one_error_line(result.stderr)


@pytest.mark.ros
def test_resume_without_a_checkpoint_is_refused_and_overridden_yaml_values_are_noted(tmp_path):
    config = tmp_path / "config"
    config.mkdir()
    for name in ("plant.yaml", "controller.yaml"):
        (config / name).write_text((REPO / "config" / name).read_text())
    (config / "sim.yaml").write_text("/**:\n  ros__parameters:\n    mode: realtime\n")
    (config / "trainer.yaml").write_text("/**:\n  ros__parameters:\n    algorithm: hjbppo\n    steps: 99\n")
    (tmp_path / "empty").mkdir()
    result = subprocess.run([sys.executable, "run_system.py", "--config", str(config), "--train", "ppo", "--mode",
                             "lockstep", "--resume", "--train-out", str(tmp_path / "empty")], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "there is none in" in one_error_line(result.stderr)
    notes = [line for line in result.stderr.splitlines() if line.startswith("note:")]
    assert len(notes) == 3
    assert all(any(text in note for note in notes) for text in ("mode: realtime", "algorithm: hjbppo", "steps: 99"))


def test_compare_prints_the_figure_it_wrote(tmp_path, capsys):
    from test_bag import write_bag

    write_bag(tmp_path / "a")
    (tmp_path / "figures").mkdir()
    assert bag_main(["compare", str(tmp_path / "a"), "--out", str(tmp_path / "figures")]) == 0
    written = tmp_path / "figures" / "compare.png"
    assert written.stat().st_size > 1000 and f"figure: {written}" in capsys.readouterr().out


@pytest.mark.ros
def test_sigint_while_a_realtime_sim_takes_a_flood_stops_it_cleanly(tmp_path):
    """SIGINT can land inside rclpy's conversion of a message (it killed a realtime sim with `RuntimeError:
    Unable to convert call argument` in 1 of 5 runs, and a sim under a flood): ATTEMPTS times, a realtime
    sim draining a flood from another process gets SIGINT mid-flood, and exits 0 without a traceback."""
    from ros_util import node_command

    from packcool_ros.processes import NodeProcesses

    for attempt in range(SIGINT_ATTEMPTS):
        namespace = f"/sigint_rt{attempt}"
        nodes = NodeProcesses(tmp_path, cwd=REPO)
        flooder = subprocess.Popen([sys.executable, str(Path(__file__).with_name("ros_flood.py")), namespace,
                                    "20000", "30", "1"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   stderr=subprocess.DEVNULL, text=True)
        try:
            assert flooder.stdout.readline().strip() == "READY"
            sim = nodes.start("sim", node_command("packcool_sim.sim_node", namespace, "mode:=realtime",
                                                  "real_time_factor:=5.0", "startup_grace:=0.0", node_file="sim.yaml"))
            flooder.stdin.write("go\n")
            flooder.stdin.flush()
            assert wait_for_log(nodes, "sim", "rejected command", 120), nodes.log("sim")   # the flood has arrived
            sim.send_signal(signal.SIGINT)
            returncode = sim.wait(timeout=60)
        finally:
            nodes.stop_all()
            flooder.kill()
            flooder.communicate()
        log = nodes.log("sim")
        assert returncode == 0 and "Traceback" not in log, (attempt, returncode, log[-3000:])


def wait_for_log(nodes, name: str, fragment: str, timeout: float) -> bool:
    """Until the node's log holds ``fragment`` (its own report that it has got that far)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if fragment in nodes.log(name):
            return True
        time.sleep(0.05)          # polling a file, not standing in for a message
    return fragment in nodes.log(name)
