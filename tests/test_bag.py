"""Bag tools on bags written here with rosbags: reader API, info, summary, recover, bad input."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from packcool_bag.cli import bag_info, bag_summary, main
from packcool_bag.reader import BagError, read_episodes
from packcool_bag.recover import recover
from packcool_bag.typestore import packcool_typestore
from packcool_sim.plant import PlantParameters, Stepper, initial_state, sample_coefficients


def write_bag(path, episodes: int = 2, steps: int = 50, retransmit: bool = True) -> list[float]:
    """A bag as the recorder writes it (PackState with real plant fields); returns each episode's reward."""
    store = packcool_typestore()
    PackState = store.types["packcool_msgs/msg/PackState"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    params = PlantParameters()
    stepper = Stepper(params)
    totals = []
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection("/pack/state", "packcool_msgs/msg/PackState", typestore=store)
    stamp = 0
    for episode in range(episodes):
        u, w = initial_state(sample_coefficients(np.random.default_rng(episode), params), params)
        sigma, reward, total = 0.0, 0.0, 0.0
        for step in range(steps + 1):
            message = PackState(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="pde"), episode=episode, step=step,
                                t=step * params.dt, dt=params.dt, x0=0.0, dx=params.dx, u=u.copy(), w=w.copy(),
                                sigma=sigma, reward=reward, terminated=False, truncated=step == steps, fail_safe=False,
                                authenticator="",
                                plant="pde", plant_parameters=np.array([0.01, 2.0, -5.0, 0.1]))
            data = store.serialize_cdr(message, "packcool_msgs/msg/PackState")
            writer.write(connection, stamp, data)
            if retransmit and step == 3:
                writer.write(connection, stamp + 1, data)        # lockstep re-send of an unanswered state
            stamp += 10_000_000
            if step % 100 == 99:
                writer.storage.close_chunk()          # the recorder closes a chunk every 0.25 s
            sigma = (step % 7) / 7.0
            result = stepper.advance(u, w, np.array([sigma]))
            u, w, reward = result.u[0], result.w[0], float(result.reward[0])
            if step < steps:
                total += reward
        totals.append(total)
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


def test_plot_export_compare(tmp_path):
    import pyarrow.parquet as pq

    totals = write_bag(tmp_path / "a", episodes=2, steps=40)
    write_bag(tmp_path / "b", episodes=1, steps=40)
    assert main(["plot", str(tmp_path / "a"), "--out", str(tmp_path / "plots")]) == 0
    figures = sorted((tmp_path / "plots").glob("*.png"))
    assert len(figures) == 2 and all(f.stat().st_size > 10_000 for f in figures)
    assert main(["export", str(tmp_path / "a"), str(tmp_path / "a.parquet")]) == 0
    table = pq.read_table(tmp_path / "a.parquet")
    assert table.num_rows == 2 * 41 and table.num_columns == 6 + 2 * 101
    rewards = table.column("reward").to_numpy()
    episode = table.column("episode").to_numpy()
    assert np.nansum(rewards[episode == 1]) == pytest.approx(totals[1], rel=1e-12)
    assert main(["export", str(tmp_path / "a"), str(tmp_path / "a.csv")]) == 0
    assert len((tmp_path / "a.csv").read_text().splitlines()) == 1 + 2 * 41
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "cmp.png")]) == 0
    assert (tmp_path / "cmp.png").stat().st_size > 10_000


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
