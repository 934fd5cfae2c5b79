"""Message authenticators with a per-run key: which states, commands and summaries came from the run's own nodes.

run_system.py draws a random key per run and hands it to its nodes in the environment
(``PACKCOOL_RUN_KEY``), never on a topic or a command line; each node signs what it publishes
(the ``authenticator`` field: HMAC-SHA256 of the fields, truncated to 128 bits) and checks what it
acts on. Any other publisher on the domain cannot produce a valid authenticator, so a forged
state, command or summary is refused. The launcher also writes the key to ``RUN/run_key`` (mode
0600), with which the bag readers tell the run's own states from anyone else's. No rclpy here.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

RUN_KEY_ENV = "PACKCOOL_RUN_KEY"
RUN_KEY_FILE = "run_key"
TAG_BYTES = 16
COMMAND_TOPIC = "cooling_command"


def command_topic(key: RunKey | None) -> str:
    """Where commands travel: the run's own topic with a run key, else the plain ``cooling_command``."""
    return key.command_topic() if key is not None else COMMAND_TOPIC


class RunKey:
    """One run's secret key: tags and checks the authenticator of each message kind."""

    def __init__(self, secret: bytes) -> None:
        if len(secret) < 16:
            raise ValueError("a run key needs at least 16 bytes")
        self.secret = secret

    @classmethod
    def generate(cls) -> RunKey:
        return cls(secrets.token_bytes(32))

    @classmethod
    def from_hex(cls, text: str) -> RunKey:
        return cls(bytes.fromhex(text.strip()))

    @classmethod
    def from_environment(cls) -> RunKey | None:
        """The key run_system.py gave this node, or None (a node started by hand: nothing is checked)."""
        text = os.environ.get(RUN_KEY_ENV, "")
        return cls.from_hex(text) if text else None

    def hex(self) -> str:
        return self.secret.hex()

    def command_topic(self) -> str:
        """The run's own command topic, ``cooling_command_<tag>``: its sim reads no other, so a flood on
        ``cooling_command`` (or on another run's topic) never queues before this run's commands."""
        return f"{COMMAND_TOPIC}_{hmac.new(self.secret, b'command topic', hashlib.sha256).hexdigest()[:12]}"

    def _tag(self, kind: bytes, parts: Iterable[bytes]) -> str:
        digest = hmac.new(self.secret, kind, hashlib.sha256)
        for part in parts:
            digest.update(struct.pack("<Q", len(part)))
            digest.update(part)
        return digest.digest()[:TAG_BYTES].hex()

    def _check(self, tag: str, expected: str) -> bool:
        return hmac.compare_digest(tag.encode(), expected.encode())

    # ------------------------------------------------------------------ states
    def state_tag(self, episode: int, step: int, t: float, dt: float, x0: float, dx: float, u: Sequence[float],
                  w: Sequence[float], sigma: float, reward: float, flags: tuple[bool, bool, bool],
                  plant: tuple[str, Sequence[str], Sequence[float], Sequence[float]] = ("", (), (), ())) -> str:
        """PackState: episode, step, the time and grid fields, u, w, sigma, reward, (terminated, truncated,
        fail_safe) and the plant's description (name, parameter_names, parameter_values, plant_parameters)."""
        name, names, values, positional = plant
        return self._tag(b"state", (struct.pack("<IIdddddd???", episode, step, t, dt, x0, dx, sigma, reward, *flags),
                                    _float_bytes(u), _float_bytes(w), name.encode(), "\n".join(names).encode(),
                                    _float_bytes(values), _float_bytes(positional)))

    def state_is_authentic(self, message) -> bool:
        """A PackState (rclpy or rosbags) carries this key's tag."""
        expected = self.state_tag(int(message.episode), int(message.step), message.t, message.dt, message.x0,
                                  message.dx, message.u, message.w, message.sigma, message.reward,
                                  (bool(message.terminated), bool(message.truncated), bool(message.fail_safe)),
                                  (message.plant, list(message.parameter_names), message.parameter_values,
                                   message.plant_parameters))
        return self._check(message.authenticator, expected)

    # ------------------------------------------------------------------ commands
    def command_tag(self, episode: int, step: int, sigma: float, policy: str, controller_id: str) -> str:
        return self._tag(b"command", (struct.pack("<IId", episode, step, sigma), policy.encode(),
                                      controller_id.encode()))

    def command_is_authentic(self, message) -> bool:
        expected = self.command_tag(int(message.episode), int(message.step), message.sigma, message.policy,
                                    message.controller_id)
        return self._check(message.authenticator, expected)

    # ------------------------------------------------------------------ episode summaries
    def summary_tag(self, message) -> str:
        """EpisodeSummary: every field but the header and the authenticator itself."""
        numbers = struct.pack("<IqIdddddII??", int(message.episode), int(message.seed), int(message.steps),
                              message.cumulative_reward, message.u_min, message.u_max, message.u_mean,
                              message.sigma_mean, int(message.rejected_commands), int(message.fail_safe_steps),
                              bool(message.terminated), bool(message.truncated))
        return self._tag(b"summary", (numbers, _float_bytes(message.coefficients), message.policy.encode(),
                                      "\n".join(message.controllers).encode(), message.run_id.encode()))

    def summary_is_authentic(self, message) -> bool:
        return self._check(message.authenticator, self.summary_tag(message))


def _float_bytes(values: Sequence[float]) -> bytes:
    return np.ascontiguousarray(values, dtype=np.float64).tobytes()


def write_key_file(key: RunKey, folder: Path) -> Path:
    """``folder/run_key``, readable by this user only."""
    path = folder / RUN_KEY_FILE
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        file.write(key.hex() + "\n")
    return path


def key_for_bag(bag: Path) -> RunKey | None:
    """The run key of a run_system bag (``RUN/run_key`` beside ``RUN/bag``), if it is there and readable."""
    folder = bag if bag.is_dir() else bag.parent
    for candidate in (folder / RUN_KEY_FILE, folder.parent / RUN_KEY_FILE):
        try:
            return RunKey.from_hex(candidate.read_text())
        except (OSError, ValueError):
            continue
    return None
