"""packcool_ros.wire against rclpy's own CDR serialisation, and on bytes that are not a CoolingCommand or a
PackState."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from packcool_msgs.msg import CoolingCommand, PackState
from rclpy.serialization import deserialize_message, serialize_message

from packcool_ros.ros_common import float_array
from packcool_ros.wire import Command, StateEncoder, WireError, decode_command, decode_state, encode_command

TEXTS = ("", "pi", "/pack/controller pid 4242", "hjbppo", "Kühlung ✓", "x" * 300, "ab" * 32)
SIGMAS = (0.0, 1.0, 0.25, -1.0, 7.0, math.inf, -math.inf, 1e-300)


def random_command(rng: np.random.Generator) -> CoolingCommand:
    message = CoolingCommand(episode=int(rng.integers(0, 2**32)), step=int(rng.integers(0, 2**32)),
                             sigma=float(rng.choice(SIGMAS)) if rng.random() < 0.5 else float(rng.normal()),
                             policy=str(rng.choice(TEXTS)), controller_id=str(rng.choice(TEXTS)),
                             authenticator=str(rng.choice(TEXTS)))
    message.header.stamp.sec = int(rng.integers(-2**31, 2**31))
    message.header.stamp.nanosec = int(rng.integers(0, 10**9))
    message.header.frame_id = "f" * int(rng.integers(0, 9))        # every alignment of the fields after it
    return message


def fields(message: CoolingCommand) -> Command:
    return Command(message.episode, message.step, message.sigma, message.policy, message.controller_id,
                   message.authenticator)


def encode(message: CoolingCommand, order: str) -> bytes:
    """CDR by hand, in either byte order (rclpy writes little endian only): checks the layout's reading."""
    out = bytearray(b"\x00\x01\x00\x00" if order == "<" else b"\x00\x00\x00\x00")

    def put(layout: str, alignment: int, *values) -> None:
        out.extend(b"\x00" * (-(len(out) - 4) % alignment))
        out.extend(struct.pack(order + layout, *values))

    def put_string(text: str) -> None:
        data = text.encode() + b"\x00"
        put("I", 4, len(data))
        out.extend(data)

    put("iI", 4, message.header.stamp.sec, message.header.stamp.nanosec)
    put_string(message.header.frame_id)
    put("II", 4, message.episode, message.step)
    put("d", 8, message.sigma)
    for text in (message.policy, message.controller_id, message.authenticator):
        put_string(text)
    return bytes(out)


def test_decoded_fields_equal_rclpy_serialisation_in_both_byte_orders():
    rng = np.random.default_rng(0)
    for _ in range(400):
        message = random_command(rng)
        data = serialize_message(message)
        assert decode_command(data) == fields(message)
        assert len(encode(message, "<")) <= len(data)        # rclpy pads the end (and leaves padding unset)
        assert decode_command(encode(message, "<")) == fields(message)
        assert decode_command(encode(message, ">")) == fields(message)
    nan = CoolingCommand(sigma=float("nan"))
    assert math.isnan(decode_command(serialize_message(nan)).sigma)


def test_every_cut_and_random_bytes_are_a_wire_error_never_another_exception():
    rng = np.random.default_rng(1)
    message = random_command(rng)
    data = serialize_message(message)
    for cut in range(len(encode(message, "<"))):     # rclpy may pad the end: cut within the fields
        with pytest.raises(WireError):
            decode_command(data[:cut])
    for _ in range(3000):
        blob = bytes(rng.integers(0, 256, size=int(rng.integers(0, 120)), dtype=np.uint8))
        if rng.random() < 0.7:
            blob = b"\x00\x01\x00\x00" + blob
        try:
            decode_command(blob)
        except WireError:
            pass


@pytest.mark.parametrize("blob, reason", [(b"", "not a CDR"), (b"\x01\x01\x00\x00" + b"\x00" * 60, "not a CDR"),
                                          (b"\x00\x07\x00\x00" + b"\x00" * 60, "not a CDR")])
def test_headers_that_are_not_cdr_are_refused(blob, reason):
    with pytest.raises(WireError, match=reason):
        decode_command(blob)


def test_a_string_without_its_nul_or_not_utf8_is_refused():
    data = bytearray(serialize_message(CoolingCommand(policy="pi", controller_id="c", authenticator="a")))
    policy_at = data.index(b"pi\x00")
    data[policy_at + 2] = ord("x")                       # the NUL that ends the policy string
    with pytest.raises(WireError, match="malformed string"):
        decode_command(bytes(data))
    data[policy_at + 2], data[policy_at] = 0, 0xFF       # a byte that starts no UTF-8 character
    with pytest.raises(WireError, match="UTF-8"):
        decode_command(bytes(data))


def random_state(rng: np.random.Generator) -> PackState:
    """A PackState with every field drawn, its sequences of any length (0 included: no alignment then)."""
    def floats(count: int) -> np.ndarray:
        values = rng.normal(size=count)
        values[rng.random(count) < 0.05] = rng.choice([math.inf, -math.inf, math.nan, 1e-300])
        return values

    message = PackState(episode=int(rng.integers(0, 2**32)), step=int(rng.integers(0, 2**32)),
                        t=float(rng.normal()), dt=float(rng.random()), x0=float(rng.normal()), dx=float(rng.random()),
                        u=float_array(floats(int(rng.choice([0, 1, 3, 101])))),
                        w=float_array(floats(int(rng.choice([0, 2, 101])))),
                        sigma=float(rng.choice(SIGMAS)), reward=float(rng.normal()),
                        terminated=bool(rng.random() < 0.5), truncated=bool(rng.random() < 0.5),
                        fail_safe=bool(rng.random() < 0.5), authenticator=str(rng.choice(TEXTS)),
                        plant=str(rng.choice(TEXTS)),
                        parameter_names=[str(rng.choice(TEXTS)) for _ in range(int(rng.integers(0, 9)))],
                        parameter_values=float_array(floats(int(rng.integers(0, 9)))),
                        plant_parameters=float_array(floats(int(rng.choice([0, 4])))))
    message.header.stamp.sec = int(rng.integers(-2**31, 2**31))
    message.header.stamp.nanosec = int(rng.integers(0, 10**9))
    message.header.frame_id = "f" * int(rng.integers(0, 9))        # every alignment of the fields after it
    return message


def test_decoded_states_equal_rclpy_serialisation():
    rng = np.random.default_rng(2)
    for _ in range(400):
        message = random_state(rng)
        state = decode_state(serialize_message(message))
        assert state.stamp == (message.header.stamp.sec, message.header.stamp.nanosec)
        for name in ("frame_id",):
            assert getattr(state, name) == getattr(message.header, name)
        for name in ("episode", "step", "terminated", "truncated", "fail_safe", "authenticator", "plant"):
            assert getattr(state, name) == getattr(message, name), name
        assert state.parameter_names == tuple(message.parameter_names)
        for name in ("t", "dt", "x0", "dx", "sigma", "reward"):
            assert np.array_equal(getattr(state, name), getattr(message, name), equal_nan=True), name
        for name in ("u", "w", "parameter_values", "plant_parameters"):
            value = getattr(state, name)
            assert value.dtype == np.float64 and np.array_equal(value, np.array(getattr(message, name)),
                                                                equal_nan=True), name
            assert value.flags.writeable, name            # torch.from_numpy warns on a read-only array


def test_every_cut_of_a_state_and_random_bytes_are_a_wire_error_never_another_exception():
    rng = np.random.default_rng(3)
    message = random_state(rng)
    message.parameter_names, message.plant = ["diffusion", "resistance"], "pde"
    data = serialize_message(message)
    end = len(data) - 3           # rclpy pads the end to 4 bytes, so a cut within the padding is still whole
    for cut in range(end):
        with pytest.raises(WireError):
            decode_state(data[:cut])
    for _ in range(3000):
        blob = bytearray(data) if rng.random() < 0.5 else bytearray(rng.integers(0, 256, size=int(
            rng.integers(0, 300)), dtype=np.uint8))
        for _ in range(int(rng.integers(1, 4))):        # forged counts and lengths, flipped bytes
            if blob:
                blob[int(rng.integers(len(blob)))] = int(rng.integers(0, 256))
        try:
            decode_state(bytes(blob))
        except WireError:
            pass


def test_encoded_commands_are_what_rclpy_serialises():
    rng = np.random.default_rng(4)
    for _ in range(400):
        message = random_command(rng)
        data = encode_command((message.header.stamp.sec, message.header.stamp.nanosec), message.episode,
                              message.step, message.sigma, message.policy, message.controller_id,
                              message.authenticator, frame_id=message.header.frame_id)
        read = deserialize_message(data, CoolingCommand)        # rclpy reads them (its own leave padding unset)
        assert fields(read) == fields(message) and read.header == message.header
        assert 0 <= len(serialize_message(message)) - len(data) < 4 and decode_command(data) == fields(message)


def test_encoded_states_are_what_rclpy_reads():
    """The sim's raw states: any plant description, node count and authenticator length; a state of another
    size than the encoder's is refused."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        message = random_state(rng)
        nx = len(message.u)
        message.w = float_array(rng.normal(size=nx))
        encoder = StateEncoder(message.header.frame_id, nx, len(message.authenticator.encode()), (
            message.plant, list(message.parameter_names), np.array(message.parameter_values),
            np.array(message.plant_parameters)))
        stamp = (message.header.stamp.sec, message.header.stamp.nanosec)
        data = encoder.encode(stamp, message.episode, message.step, (message.t, message.dt, message.x0, message.dx),
                              np.array(message.u), np.array(message.w), message.sigma, message.reward,
                              (message.terminated, message.truncated, message.fail_safe), message.authenticator)
        read = deserialize_message(data, PackState)
        for name in ("episode", "step", "terminated", "truncated", "fail_safe", "authenticator", "plant", "header",
                     "parameter_names"):
            assert getattr(read, name) == getattr(message, name), name
        for name in ("t", "dt", "x0", "dx", "sigma", "reward", "u", "w", "parameter_values", "plant_parameters"):
            assert np.array_equal(np.array(getattr(read, name)), np.array(getattr(message, name)), equal_nan=True), name
        assert len(data) <= len(serialize_message(message))          # rclpy pads the end
    with pytest.raises(ValueError, match="this encoder writes 3 nodes"):
        StateEncoder("", 3, 0, ("", [], np.zeros(0), np.zeros(0))).encode((0, 0), 0, 0, (0.0,) * 4, np.zeros(4),
                                                                            np.zeros(4), 0.0, 0.0, (False,) * 3)
