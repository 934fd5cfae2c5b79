"""A CoolingCommand read straight from the CDR bytes a raw subscription takes (no rclpy import).

Taking a command as a rosidl Python message (rclpy's deserialisation and its checked property
setters) made a sim under a flood on its command topic spend its core on messages it then
refused, and the controller's command queued behind them (issue 26). Reading the fields from the
bytes keeps refusal cheap: benchmarks/bench_wire.py prints both costs. Plain CDR (XCDR1, what
ROS 2's rmw implementations send): a 4-byte encapsulation header (byte 1 is 1 for little endian,
0 for big endian), then the fields in order, each aligned to its size counted from the end of that
header; a string is a uint32 length that counts its terminating NUL, then the bytes.
Tested against rclpy's own serialisation (tests/test_wire.py).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

ENCAPSULATION = {0: ">", 1: "<"}     # byte 1 of the header -> struct byte order


class WireError(ValueError):
    """Bytes that are not a well-formed CoolingCommand."""


class Command(NamedTuple):
    """The fields of a CoolingCommand a plant checks (the header is not one of them)."""
    episode: int
    step: int
    sigma: float
    policy: str
    controller_id: str
    authenticator: str


_LAYOUTS = {order: (struct.Struct(order + "I"), struct.Struct(order + "II"), struct.Struct(order + "d"))
            for order in ENCAPSULATION.values()}


def decode_command(data: bytes) -> Command:
    """A CoolingCommand's fields from its CDR bytes; WireError when the bytes are not one.

    Layout after the header: std_msgs/Header (int32 sec, uint32 nanosec, string frame_id), uint32
    episode, uint32 step, float64 sigma, then the strings policy, controller_id, authenticator.
    """
    if len(data) < 16 or data[0] != 0 or data[1] not in ENCAPSULATION:
        raise WireError("not a CDR-encoded message")
    uint32, two_uint32, float64 = _LAYOUTS[ENCAPSULATION[data[1]]]
    try:
        offset = 16 + uint32.unpack_from(data, 12)[0]        # past sec, nanosec and frame_id
        offset += -offset % 4
        episode, step = two_uint32.unpack_from(data, offset)
        offset += 8
        offset += -(offset - 4) % 8
        (sigma,) = float64.unpack_from(data, offset)
        offset += 8
        strings = []
        for _ in range(3):
            offset += -offset % 4
            (length,) = uint32.unpack_from(data, offset)
            start, offset = offset + 4, offset + 4 + length
            if length == 0 or offset > len(data) or data[offset - 1] != 0:
                raise WireError("malformed string")
            strings.append(data[start:offset - 1].decode())
    except struct.error:
        raise WireError("message cut short") from None
    except UnicodeDecodeError:
        raise WireError("a string is not UTF-8") from None
    return Command(episode, step, sigma, *strings)
