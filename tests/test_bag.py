"""Bag tools on bags written here with rosbags: reader API, info, summary, recover, bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.records import Message
from mcap.stream_reader import StreamReader
from rosbags.rosbag2 import StoragePlugin, Writer

from packcool_bag.cli import bag_info, bag_summary, main
from packcool_bag.reader import BagError, read_episodes
from packcool_bag.recover import recover
from packcool_bag.typestore import packcool_typestore
from packcool_sim.plant import PlantParameters, Stepper, initial_state, sample_coefficients

NAMES, VALUES = PlantParameters().report()
FAIL_SAFE_STEP = 10          # write_bag(commands=True): the step whose command never came (the watchdog's sigma 1)
CONTROLLER = "/pack/controller pid 7"


def write_bag(path, episodes: int = 2, steps: int = 50, retransmit: bool = True, commands: bool = False) -> list[float]:
    """A bag as the recorder writes it (PackState with real plant fields); returns each episode's reward.

    With ``commands``, also the controller's CoolingCommand answering each state (none for
    FAIL_SAFE_STEP, which runs on the fail-safe sigma) and the sim's EpisodeSummary of each episode.
    """
    store = packcool_typestore()
    PackState = store.types["packcool_msgs/msg/PackState"]
    Command, Summary = store.types["packcool_msgs/msg/CoolingCommand"], store.types["packcool_msgs/msg/EpisodeSummary"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    params = PlantParameters()
    stepper = Stepper(params)
    totals = []
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/pack/state", "packcool_msgs/msg/PackState", typestore=store)
    if commands:
        command_connection = writer.add_connection("/pack/cooling_command", Command.__msgtype__, typestore=store)
        summary_connection = writer.add_connection("/pack/episode", Summary.__msgtype__, typestore=store)
    stamp, sim_steps = 0, 0
    for episode in range(episodes):
        u, w = initial_state(sample_coefficients(np.random.default_rng(episode), params), params)
        sigma, reward, total, fail_safe = 0.0, 0.0, 0.0, False
        for step in range(steps + 1):
            sim_time = Time(sec=sim_steps // 100, nanosec=(sim_steps % 100) * 10_000_000)
            header = Header(stamp=sim_time, frame_id="pde")
            message = PackState(header=header, episode=episode, step=step,
                                t=step * params.dt, dt=params.dt, x0=0.0, dx=params.dx, u=u.copy(), w=w.copy(),
                                sigma=sigma, reward=reward, terminated=False, truncated=step == steps,
                                fail_safe=fail_safe, authenticator="", plant="pde", parameter_names=list(NAMES),
                                parameter_values=np.array(VALUES), plant_parameters=np.zeros(0))
            data = store.serialize_cdr(message, "packcool_msgs/msg/PackState")
            writer.write(connection, stamp, data)
            if retransmit and step == 3:
                writer.write(connection, stamp + 1, data)        # lockstep re-send of an unanswered state
            stamp += 10_000_000
            if step % 100 == 99:
                writer.storage.close_chunk()          # the recorder closes a chunk every 0.25 s
            sigma, fail_safe = (step % 7) / 7.0, False
            if commands and step == FAIL_SAFE_STEP:
                sigma, fail_safe = 1.0, True
            elif commands and step < steps:
                command = Command(header=header, episode=episode, step=step, sigma=sigma, policy="pi",
                                  controller_id=CONTROLLER, authenticator="")
                writer.write(command_connection, stamp - 5_000_000, store.serialize_cdr(command, Command.__msgtype__))
            result = stepper.advance(u, w, np.array([sigma]))
            u, w, reward = result.u[0], result.w[0], float(result.reward[0])
            if step < steps:
                total += reward
                sim_steps += 1
        totals.append(total)
        if commands:
            summary = Summary(header=header, episode=episode, seed=episode, coefficients=np.zeros(10), steps=steps,
                              cumulative_reward=total, u_min=0.0, u_max=0.0, u_mean=0.0, sigma_mean=0.5,
                              rejected_commands=episode, fail_safe_steps=1, terminated=False, truncated=True,
                              policy="pi", controllers=[f"{CONTROLLER} (pi)"], run_id="r", authenticator="")
            writer.write(summary_connection, stamp, store.serialize_cdr(summary, Summary.__msgtype__))
    writer.close()
    return totals


def test_reader_gives_episodes_as_arrays_and_drops_retransmissions(tmp_path):
    totals = write_bag(tmp_path / "bag")
    episodes = list(read_episodes(tmp_path / "bag"))
    assert [e.episode for e in episodes] == [0, 1]
    for episode, total in zip(episodes, totals):
        assert episode.u.shape == (51, 101) and episode.w.shape == (51, 101) and episode.sigma.shape == (50,)
        assert episode.truncated and episode.cumulative_reward == pytest.approx(total, rel=1e-12)
        assert np.allclose(episode.recomputed_reward, episode.reward, rtol=1e-12)
        assert np.allclose(episode.t, np.arange(51) * 0.01)


def test_info_and_summary(tmp_path, capsys):
    write_bag(tmp_path / "bag")
    info = bag_info(tmp_path / "bag")
    assert info["topics"]["/pack/state"] == {"type": "packcool_msgs/msg/PackState", "messages": 2 * 52}
    rows = bag_summary(tmp_path / "bag")
    assert len(rows) == 2 and all(r["rewards_match"] and r["steps"] == 50 and r["ended"] == "truncated" for r in rows)
    assert main(["summary", str(tmp_path / "bag")]) == 0
    assert "yes" in capsys.readouterr().out


def test_tampered_reward_is_flagged(tmp_path):
    """summary recomputes the reward from the fields: a bag whose rewards disagree says so."""
    store = packcool_typestore()
    write_bag(tmp_path / "bag", episodes=1, steps=5, retransmit=False)
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / "bag") as reader:
        records = [(c, t, store.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    writer = Writer(tmp_path / "tampered", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/pack/state", "packcool_msgs/msg/PackState", typestore=store)
    for _, stamp, message in records:
        if message.step == 2:
            message.reward = message.reward * 0.5
        writer.write(connection, stamp, store.serialize_cdr(message, "packcool_msgs/msg/PackState"))
    writer.close()
    assert [r["rewards_match"] for r in bag_summary(tmp_path / "tampered")] == [False]


def test_bad_input_one_line_errors(tmp_path):
    (tmp_path / "not_a_bag").mkdir()
    (tmp_path / "not_a_bag" / "notes.txt").write_text("hello")
    for path in (tmp_path / "missing", tmp_path / "not_a_bag"):
        with pytest.raises(BagError):
            bag_info(path)
        result = subprocess.run([sys.executable, "-m", "packcool_bag", "summary", str(path)], capture_output=True, text=True)
        assert result.returncode == 1 and result.stderr.count("\n") == 1 and result.stderr.startswith("error:")
        assert "Traceback" not in result.stderr


def test_truncated_bag_is_refused_then_recovered(tmp_path):
    write_bag(tmp_path / "bag", episodes=3, steps=300, retransmit=False)
    (mcap,) = (tmp_path / "bag").glob("*.mcap")
    cut = tmp_path / "cut"
    cut.mkdir()
    data = mcap.read_bytes()
    (cut / "cut.mcap").write_bytes(data[: int(len(data) * 0.6)])     # a killed writer: no footer, no metadata
    result = subprocess.run([sys.executable, "-m", "packcool_bag", "summary", str(cut)], capture_output=True, text=True)
    assert result.returncode == 1 and "Traceback" not in result.stderr and result.stderr.count("\n") == 1
    recovered = recover(cut, tmp_path / "recovered")
    assert 0 < recovered.messages < 3 * 301
    episodes = list(read_episodes(tmp_path / "recovered"))
    assert episodes and episodes[0].steps == 300
    assert sum(e.steps + 1 for e in episodes) == recovered.messages
    with pytest.raises(BagError):
        recover(cut, tmp_path / "recovered")                        # refuses to overwrite
    shutil.rmtree(tmp_path / "recovered")


def test_recover_takes_the_complete_records_before_a_cut_anywhere(tmp_path):
    """A full disk or a kill cuts the file at any byte, inside a record's opcode, length field or data: recover
    keeps exactly the messages of the chunks before the cut, byte for byte (a cut inside a message index's length
    field raised struct.error, seen once in ten full-disk runs), or refuses in one BagError when no channel is left."""
    write_bag(tmp_path / "bag", episodes=2, steps=150, retransmit=False)
    (mcap,) = (tmp_path / "bag").glob("*.mcap")
    data = mcap.read_bytes()
    original = recover(tmp_path / "bag", tmp_path / "whole")
    written = [message.data for message in StreamReader(str(mcap)).records if isinstance(message, Message)]
    assert original.messages == len(written) == 2 * 151
    starts = record_offsets(data)
    cuts = sorted({start + delta for start in starts for delta in (0, 1, 5, 9, 12)} | set(range(8, len(data), 1999)))
    previous, counts = 0, set()
    for number, cut in enumerate(cut for cut in cuts if cut < len(data)):
        folder = tmp_path / f"cut{number}"
        folder.mkdir()
        (folder / "cut.mcap").write_bytes(data[:cut])
        try:
            recovered = recover(folder, tmp_path / f"out{number}")
        except BagError as error:
            assert "no readable channel" in str(error) and previous == 0, (cut, error)
            continue
        copied = [message.data for message in StreamReader(str(next((tmp_path / f"out{number}").glob("*.mcap"))))
                  .records if isinstance(message, Message)]
        assert copied == written[:len(copied)] and recovered.messages == len(copied) >= previous, cut
        previous = len(copied)
        counts.add(previous)
    assert previous == len(written) and counts == {100, 251, 302}   # a cut in the summary section keeps every message


def record_offsets(data: bytes) -> list[int]:
    """Where each top-level record of an .mcap file's bytes starts (after the 8-byte magic; opcode, length, data)."""
    offsets, position = [], 8
    while position + 9 <= len(data):
        offsets.append(position)
        position += 9 + int.from_bytes(data[position + 1:position + 9], "little")
    return offsets


def test_plot_and_compare(tmp_path):
    write_bag(tmp_path / "a", episodes=2, steps=40)
    write_bag(tmp_path / "b", episodes=1, steps=40)
    assert main(["plot", str(tmp_path / "a"), "--out", str(tmp_path / "plots")]) == 0
    figures = sorted((tmp_path / "plots").glob("*.png"))
    assert len(figures) == 2 and all(f.stat().st_size > 10_000 for f in figures)
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "cmp.png")]) == 0
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_export_read_back_with_pandas_agrees_with_summary(tmp_path, capsys, suffix):
    """One row per step with the applied command, stamps and node positions; the episode table is the summary's."""
    import pandas as pd

    totals = write_bag(tmp_path / "bag", episodes=2, steps=40, commands=True)
    out = tmp_path / f"run{suffix}"
    assert main(["export", str(tmp_path / "bag"), str(out)]) == 0      # the CLI in this process
    printed = capsys.readouterr()
    assert "82 step rows" in printed.out, printed.err
    read = pd.read_parquet if suffix == ".parquet" else pd.read_csv
    steps, episodes = read(out), read(tmp_path / f"run.episodes{suffix}")
    assert main(["summary", "--json", str(tmp_path / "bag")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert len(steps) == 2 * 41 and list(episodes["episode"]) == [row["episode"] for row in summary]
    for row, (_, exported) in zip(summary, episodes.iterrows()):
        for name in ("steps", "cumulative_reward", "recomputed_reward", "u_min", "u_max", "sigma_mean",
                     "fail_safe_steps", "watchdog_trips", "ended", "partial"):
            expected = pytest.approx(row[name], rel=1e-12) if isinstance(row[name], float) else row[name]
            assert exported[name] == expected, name
        assert exported["controllers"] == "; ".join(row["controllers"]) == f"{CONTROLLER} (pi)"
        assert exported["sim_rejected_commands"] == row["episode"] and exported["sim_run_id"] == "r"
        of_episode = steps[steps["episode"] == row["episode"]]
        assert of_episode["reward"].sum() == pytest.approx(row["cumulative_reward"], rel=1e-12) == totals[row["episode"]]
        assert of_episode["sigma"].mean() == pytest.approx(row["sigma_mean"], rel=1e-12)
        assert int(of_episode["fail_safe"].sum()) == row["fail_safe_steps"] == 1
    first = steps[steps["episode"] == 1].reset_index(drop=True)
    assert list(first["step"]) == list(range(41)) and np.allclose(first["t"], np.arange(41) * 0.01)
    assert list(first["stamp_ns"]) == [(40 + k) * 10_000_000 for k in range(41)]      # sim time since the sim started
    assert first["log_time_ns"].is_monotonic_increasing and first["log_time_ns"].iloc[0] > 0
    assert np.isnan(first["sigma"].iloc[0]) and first["controller_id"].fillna("").iloc[0] == ""
    applied = first.iloc[1:]
    fail_safe = applied["step"] == FAIL_SAFE_STEP + 1
    assert list(applied["fail_safe"]) == list(fail_safe) and applied.loc[fail_safe, "sigma"].item() == 1.0
    assert set(applied.loc[~fail_safe, "controller_id"]) == {CONTROLLER}
    assert applied.loc[fail_safe, "controller_id"].fillna("").item() == ""
    assert list(first["truncated"]) == [False] * 40 + [True] and not first["terminated"].any()
    assert np.allclose(first[[f"x_{i}" for i in range(101)]].iloc[7], np.linspace(0, 1, 101))
    assert first["parameter.resistance"].iloc[0] == 2.0 and first["parameter.heat_capacity"].iloc[0] == 1.0
    assert {f"parameter.{name}" for name in NAMES} <= set(first.columns)
    episode = list(read_episodes(tmp_path / "bag"))[1]
    assert np.array_equal(first[[f"u_{i}" for i in range(101)]].to_numpy(), episode.u)
    assert np.array_equal(first[[f"w_{i}" for i in range(101)]].to_numpy(), episode.w)


def test_export_selects_episodes_and_a_time_range(tmp_path, capsys):
    import pyarrow.parquet as pq

    write_bag(tmp_path / "bag", episodes=3, steps=30, commands=True)
    out = tmp_path / "part.parquet"
    assert main(["export", str(tmp_path / "bag"), str(out), "--episode", "0", "2", "--start", "0.1", "--end", "0.2"]) == 0
    table = pq.read_table(out).to_pydict()
    assert sorted(set(table["episode"])) == [0, 2] and table["step"] == list(range(10, 21)) * 2
    assert pq.read_table(tmp_path / "part.episodes.parquet").column("episode").to_pylist() == [0, 2]
    for bad in (["--episode", "7"], ["--start", "5"], ["--start", "0.2", "--end", "0.1"], ["--start", "nan"]):
        capsys.readouterr()
        assert main(["export", str(tmp_path / "bag"), str(tmp_path / "x.csv"), *bad]) == 1
        error = capsys.readouterr().err
        assert error.startswith("error:") and error.count("\n") == 1, bad
    assert main(["export", str(tmp_path / "bag"), str(tmp_path / "x.txt")]) == 1
    assert not (tmp_path / "x.csv").exists()
    for unwritable in (tmp_path / "no_such_folder" / "x.csv", Path("/proc/packcool.parquet")):
        capsys.readouterr()
        assert main(["export", str(tmp_path / "bag"), str(unwritable)]) == 1
        error = capsys.readouterr().err
        assert error.startswith("error:") and error.count("\n") == 1 and "Traceback" not in error, error
    assert not (tmp_path / "no_such_folder").exists()


@pytest.mark.ros
def test_play_publishes_the_recorded_states(tmp_path):
    import rclpy
    from packcool_msgs.msg import PackState

    from packcool_ros.ros_common import STATE_QOS

    write_bag(tmp_path / "bag", episodes=1, steps=100, retransmit=False)
    rclpy.init()
    try:
        node = rclpy.create_node("play_listener")
        received: list[PackState] = []
        node.create_subscription(PackState, "/pack/state", received.append, STATE_QOS)
        player = subprocess.Popen([sys.executable, "-m", "packcool_bag", "play", str(tmp_path / "bag"), "--rate", "0.5",
                                   "--wait", "30"],      # discovery can take seconds on a loaded machine
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 60
        while player.poll() is None and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        for _ in range(20):
            rclpy.spin_once(node, timeout_sec=0.05)
        output = player.stdout.read()
        assert player.returncode == 0, output
        assert "played 101 messages" in output
        steps = [m.step for m in received]
        assert steps == list(range(101))          # the player waited for this subscriber: nothing missed
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_bag_without_packcool_topics_is_refused(tmp_path):
    store = packcool_typestore()
    String = store.types["std_msgs/msg/String"]
    writer = Writer(tmp_path / "other", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
    writer.write(connection, 1, store.serialize_cdr(String(data="hi"), "std_msgs/msg/String"))
    writer.close()
    for command in ("info", "summary"):
        result = subprocess.run([sys.executable, "-m", "packcool_bag", command, str(tmp_path / "other")],
                                capture_output=True, text=True)
        assert result.returncode == 1 and result.stderr.count("\n") == 1 and "packcool" in result.stderr


def test_partial_episodes_are_listed_flagged_and_counted_alike_by_info_and_summary(tmp_path):
    """A recorder that joined late (no step 0..4) and a recording cut before the end: both listed, flagged."""
    store = packcool_typestore()
    write_bag(tmp_path / "full", episodes=3, steps=20, retransmit=False)
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / "full") as reader:
        records = [(c, t, raw, store.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    writer = Writer(tmp_path / "partial", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/pack/state", "packcool_msgs/msg/PackState", typestore=store)
    for _, stamp, raw, message in records:
        late_start = message.episode == 0 and message.step < 5
        gap = message.episode == 1 and message.step == 7
        cut = message.episode == 2 and message.step > 12
        if not (late_start or gap or cut):
            writer.write(connection, stamp, raw)
    writer.close()
    rows = {r["episode"]: r for r in bag_summary(tmp_path / "partial")}
    assert sorted(rows) == [0, 1, 2] and all(r["partial"] for r in rows.values())
    assert (rows[0]["first_step"], rows[0]["last_step"], rows[0]["steps"], rows[0]["ended"]) == (5, 20, 15, "truncated")
    assert rows[1]["missing_steps"] == 1 and rows[1]["ended"] == "truncated"
    assert (rows[2]["last_step"], rows[2]["ended"]) == (12, "cut off")
    assert all(r["rewards_match"] for r in rows.values())
    info = bag_info(tmp_path / "partial")
    assert (info["episodes"], info["partial_episodes"]) == (3, 3)
    assert [r["partial"] for r in bag_summary(tmp_path / "full")] == [False] * 3


def test_summary_names_who_commanded_each_episode(tmp_path, capsys):
    store = packcool_typestore()
    write_bag(tmp_path / "bag", episodes=1, steps=5, retransmit=False)
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / "bag") as reader:
        records = [(c.topic, t, raw) for c, t, raw in reader.messages()]
    writer = Writer(tmp_path / "commanded", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    states = writer.add_connection("/pack/state", "packcool_msgs/msg/PackState", typestore=store)
    commands = writer.add_connection("/pack/cooling_command", "packcool_msgs/msg/CoolingCommand", typestore=store)
    summaries = writer.add_connection("/pack/episode", "packcool_msgs/msg/EpisodeSummary", typestore=store)
    Command, Summary = store.types["packcool_msgs/msg/CoolingCommand"], store.types["packcool_msgs/msg/EpisodeSummary"]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    header = Header(stamp=Time(sec=0, nanosec=0), frame_id="")
    for _, stamp, raw in records:
        writer.write(states, stamp, raw)
        for sender in ("/pack/controller pid 7", "stray"):
            command = Command(header=header, episode=0, step=0, sigma=0.5, policy="pi", controller_id=sender,
                              authenticator="")
            writer.write(commands, stamp, store.serialize_cdr(command, Command.__msgtype__))
    summary = Summary(header=header, episode=0, seed=0, coefficients=np.zeros(2), steps=5, cumulative_reward=-1.0,
                      u_min=0.0, u_max=0.0, u_mean=0.0, sigma_mean=0.5, rejected_commands=6, fail_safe_steps=0,
                      terminated=False, truncated=True, policy="pi", controllers=["/pack/controller pid 7 (pi)"],
                      run_id="r", authenticator="")
    writer.write(summaries, records[-1][1] + 1, store.serialize_cdr(summary, Summary.__msgtype__))
    writer.close()
    (row,) = bag_summary(tmp_path / "commanded")
    assert row["controllers"] == ["/pack/controller pid 7 (pi)"]
    assert row["senders"] == ["/pack/controller pid 7 (pi)", "stray (pi)"]
    assert main(["summary", str(tmp_path / "commanded")]) == 0
    assert "/pack/controller pid 7 (pi)" in capsys.readouterr().out


def test_info_names_the_policy_of_every_command_topic(tmp_path, capsys):
    """A bag of two plants (one recorder, ``namespaces``), each commanded by another policy, no summaries."""
    store = packcool_typestore()
    write_bag(tmp_path / "bag", episodes=1, steps=5, retransmit=False)
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / "bag") as reader:
        records = [(t, raw) for _, t, raw in reader.messages()]
    writer = Writer(tmp_path / "two", version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    Command, Header = store.types["packcool_msgs/msg/CoolingCommand"], store.types["std_msgs/msg/Header"]
    header = Header(stamp=store.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="")
    for namespace, policy in (("/a/sim0", "pi"), ("/a/sim1", "hjbppo")):
        states = writer.add_connection(f"{namespace}/state", "packcool_msgs/msg/PackState", typestore=store)
        commands = writer.add_connection(f"{namespace}/cooling_command", Command.__msgtype__, typestore=store)
        for stamp, raw in records:
            writer.write(states, stamp, raw)
            writer.write(commands, stamp, store.serialize_cdr(Command(
                header=header, episode=0, step=0, sigma=0.5, policy=policy, controller_id=policy,
                authenticator=""), Command.__msgtype__))
    writer.close()
    assert main(["info", str(tmp_path / "two")]) == 0
    assert "policies: hjbppo, pi" in capsys.readouterr().out
