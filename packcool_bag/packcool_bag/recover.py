"""Salvage a bag whose writer was killed: copy every complete record into a new, finalised bag.

A killed writer (or a full disk) leaves an .mcap without summary or footer and no metadata.yaml,
cut anywhere, even inside a record's length field. The mcap stream reader walks the file record by
record (chunks are self-contained) up to the last complete record before the cut; everything read is
written again with the rosbags writer, which adds the index, the summary and metadata.yaml. The
rosbags writer stores no chunk CRCs, so damage inside a chunk is not detected here: the bag readers
skip a message that does not deserialise.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.rosbag2 import StoragePlugin, Writer

from packcool_bag.reader import BagError
from packcool_bag.typestore import packcool_typestore
from packcool_sim.authenticity import key_for_bag, write_key_file


@dataclass
class Recovery:
    output: Path
    messages: int                  # messages copied
    per_topic: dict[str, int]
    stopped_by: str                # why reading ended: "end of file" or the error at the cut


class ExactReads:
    """A binary file whose ``read(n)`` returns n bytes or raises EOFError: the mcap reader takes a short read at
    the cut for the whole field (a record cut inside its data would be copied truncated, one cut inside a length
    field raised struct.error)."""

    def __init__(self, handle: BinaryIO) -> None:
        self.handle = handle

    def read(self, length: int = -1) -> bytes:
        data = self.handle.read(length)
        if data and 0 <= length != len(data):     # nothing at all: the mcap reader's own end of file
            raise EOFError(f"the file ends inside a record ({len(data)} of its {length} bytes)")
        return data


def find_mcap(path: Path) -> Path:
    if path.is_file() and path.suffix == ".mcap":
        return path
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not files:
        raise BagError(f"{path}: no .mcap file to recover")
    return files[0]


def recover(source: str | Path, output: str | Path) -> Recovery:
    """Copy the readable part of ``source`` (a bag folder or .mcap file) into the new bag ``output``."""
    mcap_path, output = find_mcap(Path(source)), Path(output)
    if output.exists():
        raise BagError(f"{output} already exists; choose a new folder")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    stopped_by = "end of file"
    with mcap_path.open("rb") as handle:
        try:
            for record in StreamReader(ExactReads(handle), skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
        except (McapError, EOFError, ValueError, OverflowError, MemoryError, struct.error) as error:   # the cut,
            # or damage: a partial record, or random bytes whose length fields overflow or ask for more than exists
            stopped_by = f"{type(error).__name__} at the cut" if not str(error) else str(error).splitlines()[0]
    if not channels:
        raise BagError(f"{mcap_path}: no readable channel in the file")
    typestore = packcool_typestore()
    writer = Writer(output, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connections, per_topic = {}, {}
    try:
        for channel_id, channel in channels.items():
            type_name = schemas[channel.schema_id].name if channel.schema_id in schemas else ""
            if type_name not in typestore.fielddefs:
                continue
            connections[channel_id] = writer.add_connection(channel.topic, type_name, typestore=typestore)
            per_topic[channel.topic] = 0
        for message in messages:
            connection = connections.get(message.channel_id)
            if connection is not None:
                writer.write(connection, message.log_time, message.data)
                per_topic[connection.topic] += 1
    finally:
        writer.close()
    key = key_for_bag(mcap_path if mcap_path.parent.name != Path(source).name else Path(source))
    if key is not None:              # the run's key comes along, so the readers still tell its states apart
        write_key_file(key, output)
    return Recovery(output, sum(per_topic.values()), per_topic, stopped_by)
