"""The live view: run_system.py --live serves the run over the Foxglove WebSocket protocol (real nodes, a real client)."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import websockets

REPO = Path(__file__).resolve().parent.parent
SUBPROTOCOL = "foxglove.sdk.v1"       # what foxglove-sdk 0.30 speaks (it refuses foxglove.websocket.v1)
MESSAGE_DATA = 1                      # binary opcode: subscription id (u32), log time (u64), payload


def live_port(out: Path, run: subprocess.Popen, timeout: float = 120.0) -> int:
    """The port the live node logged in RUN/live.log (it was started with port 0: any free one)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and run.poll() is None:
        for log in out.glob("*/live.log"):
            found = re.search(r"ws://127\.0\.0\.1:(\d+)", log.read_text())
            if found:
                return int(found.group(1))
        time.sleep(0.1)
    raise AssertionError(f"no live view port logged (run_system exit code {run.poll()})")


async def watch(port: int, states_wanted: int, timeout: float) -> tuple[dict, list[dict], list[dict]]:
    """Subscribe to the state and episode channels; (advertised channels, states, summaries) once a summary and
    ``states_wanted`` states after it have arrived, or at ``timeout``."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None) as socket:
        assert socket.subprotocol == SUBPROTOCOL
        channels: dict[str, dict] = {}
        while not {"/pack/state", "/pack/episode", "/pack/cooling_command"} <= set(channels):
            message = json.loads(await asyncio.wait_for(socket.recv(), timeout))
            if message["op"] == "advertise":
                channels.update({channel["topic"]: channel for channel in message["channels"]})
        subscriptions = {1: "/pack/state", 2: "/pack/episode"}
        await socket.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": number, "channelId": channels[topic]["id"]} for number, topic in subscriptions.items()]}))
        states: list[dict] = []
        summaries: list[dict] = []
        after_summary = 0
        deadline = time.monotonic() + timeout
        while after_summary < states_wanted and time.monotonic() < deadline:
            data = await asyncio.wait_for(socket.recv(), max(0.1, deadline - time.monotonic()))
            if not isinstance(data, bytes) or data[0] != MESSAGE_DATA:
                continue
            _, subscription, _ = struct.unpack_from("<BIQ", data)
            payload = json.loads(data[13:])
            if subscriptions[subscription] == "/pack/state":
                states.append(payload)
                after_summary += bool(summaries) and payload["episode"] > summaries[0]["episode"]
            else:
                summaries.append(payload)
        return channels, states, summaries


@pytest.mark.ros
def test_run_system_live_serves_states_and_summaries_to_a_websocket_client(tmp_path):
    run = subprocess.Popen([sys.executable, "run_system.py", "--policy", "pi", "--episodes", "20", "--mode", "realtime",
                            "--real-time-factor", "4", "--no-record", "--live", "0", "--out", str(tmp_path)],
                           cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        port = live_port(tmp_path, run)
        channels, states, summaries = asyncio.run(watch(port, states_wanted=10, timeout=120.0))
    finally:
        run.send_signal(signal.SIGINT)
        output = run.communicate(timeout=120)[0]
    assert run.returncode == 128 + signal.SIGINT, output
    assert json.loads(channels["/pack/state"]["schema"])["properties"]["u"]["type"] == "array"
    assert summaries and states, output
    summary = summaries[0]
    assert summary["steps"] == 1000 and summary["policy"] == "pi" and summary["truncated"] is True
    assert summary["cumulative_reward"] < 0 and len(summary["coefficients"]) == 10
    for state in states:
        assert len(state["x"]) == len(state["u"]) == len(state["w"]) == 101
        assert state["x"][0] == 0.0 and abs(state["x"][-1] - 1.0) < 1e-12
        assert min(state["u"]) == state["u_min"] and max(state["u"]) == state["u_max"]
    order = [(s["episode"], s["step"]) for s in states]
    assert order == sorted(order) and len(set(order)) == len(order)      # in order, each state once
    ended = [s for s in states if s["episode"] == summary["episode"] and s["truncated"]]
    assert ended and ended[0]["step"] == 1000                           # the last state of an episode always goes out
    assert any(s["episode"] > summary["episode"] and 0 <= s["sigma"] <= 1 for s in states)
    assert "live: forwarded" in (next(tmp_path.glob("*/live.log"))).read_text()
