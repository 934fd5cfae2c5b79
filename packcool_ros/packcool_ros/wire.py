"""CoolingCommand and PackState read straight from the CDR bytes a raw subscription takes, and a
CoolingCommand written as them (no rclpy import).

Taking a command as a rosidl Python message (rclpy's deserialisation and its checked property
setters) made a sim under a flood on its command topic spend its core on messages it then
refused, and the controller's command queued behind them (issue 26). Reading the fields from the
bytes keeps refusal cheap: benchmarks/bench_wire.py prints both costs. Plain CDR (XCDR1, what
ROS 2's rmw implementations send): a 4-byte encapsulation header (byte 1 is 1 for little endian,
0 for big endian), then the fields in order, each aligned to its size counted from the end of that
header; a string is a uint32 length that counts its terminating NUL, then the bytes; a sequence is a
uint32 count, then its elements (the first aligned to its size, none when the count is 0).
The trainer and the controller take states the same way (rclpy's PackState deserialisation cost
~25 us of a ~0.7 ms lockstep step) and publish their commands as bytes (~10 us saved again).
Tested against rclpy's own serialisation (tests/test_wire.py).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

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


class State:
    """The fields of a PackState (the rosidl message's names; the header as ``stamp`` (sec, nanosec) and
    ``frame_id``; parameter_names a tuple). u, w, parameter_values and plant_parameters are float64 arrays
    (copies: torch.from_numpy warns on the read-only views of bytes)."""

    __slots__ = ("stamp", "frame_id", "episode", "step", "t", "dt", "x0", "dx", "u", "w", "sigma", "reward",
                 "terminated", "truncated", "fail_safe", "authenticator", "plant", "parameter_names",
                 "parameter_values", "plant_parameters")

    def __init__(self, **fields: object) -> None:
        for name, value in fields.items():
            setattr(self, name, value)


_STATE_LAYOUTS = {order: {"uint32": struct.Struct(order + "I"), "stamp": struct.Struct(order + "iI"),
                          "two_uint32": struct.Struct(order + "II"), "grid": struct.Struct(order + "dddd"),
                          "two_float64": struct.Struct(order + "dd"), "flags": struct.Struct(order + "???"),
                          "float64": np.dtype(order + "f8")}
                  for order in ENCAPSULATION.values()}


def _string(data: bytes, offset: int, uint32: struct.Struct) -> tuple[str, int]:
    offset += -offset % 4
    (length,) = uint32.unpack_from(data, offset)
    start, offset = offset + 4, offset + 4 + length
    if length == 0 or offset > len(data) or data[offset - 1] != 0:
        raise WireError("malformed string")
    return data[start:offset - 1].decode(), offset


def _float64s(data: bytes, offset: int, layout: dict) -> tuple[np.ndarray, int]:
    offset += -offset % 4
    (count,) = layout["uint32"].unpack_from(data, offset)
    offset += 4
    if count == 0:
        return np.zeros(0), offset
    offset += -(offset - 4) % 8
    if offset + 8 * count > len(data):
        raise WireError("message cut short")
    values = np.frombuffer(data, dtype=layout["float64"], count=count, offset=offset)
    return values.astype(np.float64), offset + 8 * count      # a writable copy (torch warns on read-only arrays)


def _description(data: bytes, offset: int, layout: dict) -> tuple[str, tuple[str, ...], np.ndarray, np.ndarray]:
    """The plant's name, parameter_names, parameter_values and plant_parameters from ``offset`` on."""
    uint32 = layout["uint32"]
    plant, offset = _string(data, offset, uint32)
    offset += -offset % 4
    (count,) = uint32.unpack_from(data, offset)
    offset += 4
    if count > len(data):
        raise WireError("message cut short")
    names = []
    for _ in range(count):
        name, offset = _string(data, offset, uint32)
        names.append(name)
    parameter_values, offset = _float64s(data, offset, layout)
    plant_parameters, offset = _float64s(data, offset, layout)
    return plant, tuple(names), parameter_values, plant_parameters


# The plant descriptions read lately, by (offset, the bytes from there): a plant's states all end the same way
_DESCRIPTIONS: dict[tuple[int, bytes], tuple[str, tuple[str, ...], np.ndarray, np.ndarray]] = {}


def decode_state(data: bytes) -> State:
    """A PackState's fields from its CDR bytes; WireError when the bytes are not one.

    Layout after the header: std_msgs/Header (int32 sec, uint32 nanosec, string frame_id), uint32 episode,
    uint32 step, float64 t, dt, x0, dx, float64[] u, w, float64 sigma, reward, bool terminated, truncated,
    fail_safe, string authenticator, plant, string[] parameter_names, float64[] parameter_values,
    plant_parameters.
    """
    if len(data) < 16 or data[0] != 0 or data[1] not in ENCAPSULATION:
        raise WireError("not a CDR-encoded message")
    layout = _STATE_LAYOUTS[ENCAPSULATION[data[1]]]
    uint32 = layout["uint32"]
    try:
        stamp = layout["stamp"].unpack_from(data, 4)
        frame_id, offset = _string(data, 12, uint32)
        offset += -offset % 4
        episode, step = layout["two_uint32"].unpack_from(data, offset)
        offset += 8
        offset += -(offset - 4) % 8
        t, dt, x0, dx = layout["grid"].unpack_from(data, offset)
        u, offset = _float64s(data, offset + 32, layout)
        w, offset = _float64s(data, offset, layout)
        offset += -(offset - 4) % 8
        sigma, reward = layout["two_float64"].unpack_from(data, offset)
        terminated, truncated, fail_safe = layout["flags"].unpack_from(data, offset + 16)
        authenticator, offset = _string(data, offset + 19, uint32)
        key = (offset, data[offset:])
        described = _DESCRIPTIONS.get(key)
        if described is None:
            described = _DESCRIPTIONS[key] = _description(data, offset, layout)
            if len(_DESCRIPTIONS) > 16:
                del _DESCRIPTIONS[next(iter(_DESCRIPTIONS))]
        plant, names, parameter_values, plant_parameters = described
    except struct.error:
        raise WireError("message cut short") from None
    except UnicodeDecodeError:
        raise WireError("a string is not UTF-8") from None
    return State(stamp=stamp, frame_id=frame_id, episode=episode, step=step, t=t, dt=dt, x0=x0, dx=dx, u=u, w=w,
                 sigma=sigma, reward=reward, terminated=terminated, truncated=truncated, fail_safe=fail_safe,
                 authenticator=authenticator, plant=plant, parameter_names=names, parameter_values=parameter_values,
                 plant_parameters=plant_parameters)


_COUNTERS, _GRID, _NUMBERS = struct.Struct("<II"), struct.Struct("<dddd"), struct.Struct("<dd???")
_STAMP, _FLOAT64 = struct.Struct("<iI"), struct.Struct("<d")


def _put_string(out: bytearray, text: str) -> None:
    out.extend(b"\x00" * (-len(out) % 4))
    data = text.encode()
    out.extend(struct.pack("<I", len(data) + 1))
    out.extend(data)
    out.extend(b"\x00")


def encode_command(stamp: tuple[int, int], episode: int, step: int, sigma: float, policy: str, controller_id: str,
                   authenticator: str = "", frame_id: str = "") -> bytes:
    """A CoolingCommand as little-endian CDR (what rclpy's serialisation writes), for a raw publish."""
    out = bytearray(b"\x00\x01\x00\x00")
    out.extend(_STAMP.pack(*stamp))
    _put_string(out, frame_id)
    out.extend(b"\x00" * (-len(out) % 4))
    out.extend(_COUNTERS.pack(episode, step))
    out.extend(b"\x00" * (-(len(out) - 4) % 8))
    out.extend(_FLOAT64.pack(sigma))
    for text in (policy, controller_id, authenticator):
        _put_string(out, text)
    return bytes(out)


def _put_float64s(out: bytearray, values: np.ndarray) -> int:
    """A float64 sequence at the end of ``out``; the offset of its first element."""
    out.extend(b"\x00" * (-len(out) % 4))
    out.extend(struct.pack("<I", len(values)))
    if len(values):
        out.extend(b"\x00" * (-(len(out) - 4) % 8))
    start = len(out)
    out.extend(np.ascontiguousarray(values, dtype="<f8").tobytes())
    return start


class StateEncoder:
    """PackStates of one plant as little-endian CDR bytes (what rclpy's serialisation writes), for a raw publish.
    The layout is fixed by the plant (frame_id, node count, the length of the authenticator, the name and the
    parameters), so a state costs a copy of the template and its numbers written in place (~4x faster than
    filling a rosidl message and serialising it)."""

    def __init__(self, frame_id: str, nx: int, authenticator_length: int,
                 plant: tuple[str, list[str], np.ndarray, np.ndarray]) -> None:
        name, names, values, positional = plant
        out = bytearray(b"\x00\x01\x00\x00")
        out.extend(_STAMP.pack(0, 0))
        _put_string(out, frame_id)
        out.extend(b"\x00" * (-len(out) % 4))
        self.counters = len(out)
        out.extend(_COUNTERS.pack(0, 0))
        out.extend(b"\x00" * (-(len(out) - 4) % 8))
        self.grid = len(out)
        out.extend(_GRID.pack(0.0, 0.0, 0.0, 0.0))
        self.nx = nx
        self.u = _put_float64s(out, np.zeros(nx))
        self.w = _put_float64s(out, np.zeros(nx))
        out.extend(b"\x00" * (-(len(out) - 4) % 8))
        self.numbers = len(out)
        out.extend(_NUMBERS.pack(0.0, 0.0, False, False, False))
        _put_string(out, "\x00" * authenticator_length)
        self.authenticator, self.authenticator_length = len(out) - 1 - authenticator_length, authenticator_length
        _put_string(out, name)
        out.extend(b"\x00" * (-len(out) % 4))
        out.extend(struct.pack("<I", len(names)))
        for text in names:
            _put_string(out, text)
        _put_float64s(out, values)
        _put_float64s(out, positional)
        self.template = bytes(out)

    def encode(self, stamp: tuple[int, int], episode: int, step: int, grid: tuple[float, float, float, float],
               u: np.ndarray, w: np.ndarray, sigma: float, reward: float, flags: tuple[bool, bool, bool],
               authenticator: str = "") -> bytes:
        """One state: ``grid`` is (t, dt, x0, dx), ``flags`` (terminated, truncated, fail_safe); u and w of the
        plant's nx nodes, an authenticator of the length the encoder was made for (ValueError otherwise)."""
        tag = authenticator.encode()
        if len(u) != self.nx or len(w) != self.nx or len(tag) != self.authenticator_length:
            raise ValueError(f"a state of {len(u)} / {len(w)} nodes and a {len(tag)}-byte authenticator: this "
                             f"encoder writes {self.nx} nodes and {self.authenticator_length} bytes")
        out = bytearray(self.template)
        _STAMP.pack_into(out, 4, *stamp)
        _COUNTERS.pack_into(out, self.counters, episode, step)
        _GRID.pack_into(out, self.grid, *grid)
        view = memoryview(out)
        view[self.u:self.u + 8 * self.nx] = np.ascontiguousarray(u, dtype="<f8").data.cast("B")
        view[self.w:self.w + 8 * self.nx] = np.ascontiguousarray(w, dtype="<f8").data.cast("B")
        _NUMBERS.pack_into(out, self.numbers, sigma, reward, *flags)
        out[self.authenticator:self.authenticator + len(tag)] = tag
        return bytes(out)
