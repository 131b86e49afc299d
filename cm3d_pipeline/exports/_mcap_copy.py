"""Copy an MCAP file record by record (raw bytes, no re-encoding) and merge one new channel in."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mcap.reader import make_reader
from mcap.well_known import MessageEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from cm3d_pipeline.sensors.writer import CHUNK_SIZE_BYTES  # as the sensor-log writer: its chunks, all indexes
from cm3d_pipeline.storage import as_path, open_for_reading



def copy_with_channel(
    src: Path,
    dst: Path,
    *,
    topic: str,
    schema_name: str,
    schema_data: bytes,
    messages: Sequence[tuple[int, bytes]],
    compression: CompressionType = CompressionType.LZ4,
) -> int:
    """Write `src` to `dst` with a new protobuf channel `topic` whose messages are merged in time order.

    Every schema, channel, message (with its log and publish time and sequence), metadata record
    and attachment of `src` is copied as it is. The new channel reuses a schema of `src` with
    the same name and encoding when there is one, else registers `schema_data`.

    Args:
        src: The input MCAP file (seekable, with a summary).
        dst: The file to write (created or truncated).
        topic: The new channel's topic; `src` must not have it.
        schema_name: Protobuf full name of the new channel's message type.
        schema_data: Serialized FileDescriptorSet of that type.
        messages: (log_time ns, serialized message) of the new channel, any order; a message is
            written after the copied messages of the same log time.
        compression: of the written chunks. LZ4 by default: a log is mostly JPEG images, which
            zstd barely shrinks, and recompressing is most of a copy's time (a 40-keyframe
            nuScenes-size log: 0.62 s and 121 MB with LZ4, 1.45 s and 96 MB with zstd, 0.46 s and
            128 MB uncompressed).

    Returns:
        The number of messages copied from `src`.
    """
    extra = sorted(messages, key=lambda m: m[0])
    with open_for_reading(as_path(src)) as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        header = reader.get_header()
        summary = reader.get_summary()
        writer = Writer(f_out, chunk_size=CHUNK_SIZE_BYTES, compression=compression)
        writer.start(profile=header.profile, library=f"{LIBRARY_IDENTIFIER} (cm3d export)")
        schema_ids: dict[int, int] = {0: 0}
        for schema in summary.schemas.values():
            schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel_ids = {
            ch.id: writer.register_channel(ch.topic, ch.message_encoding, schema_ids[ch.schema_id], dict(ch.metadata))
            for ch in summary.channels.values()
        }
        same = [s for s in summary.schemas.values() if s.name == schema_name and s.encoding == "protobuf"]
        new_schema = schema_ids[same[0].id] if same else writer.register_schema(schema_name, "protobuf", schema_data)
        new_channel = writer.register_channel(topic, MessageEncoding.Protobuf, new_schema)
        k, copied = 0, 0
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            while k < len(extra) and extra[k][0] < message.log_time:
                writer.add_message(new_channel, extra[k][0], extra[k][1], extra[k][0], k)
                k += 1
            writer.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
            copied += 1
        for j in range(k, len(extra)):
            writer.add_message(new_channel, extra[j][0], extra[j][1], extra[j][0], j)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        for attachment in reader.iter_attachments():
            writer.add_attachment(attachment.create_time, attachment.log_time, attachment.name,
                                  attachment.media_type, attachment.data)
        writer.finish()
    return copied
