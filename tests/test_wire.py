"""packcool_ros.wire against rclpy's own CDR serialisation, and on bytes that are not a CoolingCommand."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from packcool_msgs.msg import CoolingCommand
from rclpy.serialization import serialize_message

from packcool_ros.wire import Command, WireError, decode_command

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
