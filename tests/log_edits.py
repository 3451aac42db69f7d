"""Planting changes in a real log: a copy, message by message, with decoded payloads edited."""

from __future__ import annotations

import json


def rewrite_log(src, dst, change) -> None:
    """Copy an MCAP log message by message, letting ``change(topic, obj)`` edit decoded JSON payloads."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start(profile="rac", library="test")
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, dict(m.metadata))
        for a in reader.iter_attachments():
            writer.add_attachment(
                create_time=a.create_time, log_time=a.log_time, name=a.name, media_type=a.media_type, data=a.data
            )
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            obj = json.loads(msg.data)
            obj = change(channel.topic, obj)
            writer.add_message(
                channels[channel.id], msg.log_time, json.dumps(obj).encode(), msg.publish_time, msg.sequence
            )
        writer.finish()
