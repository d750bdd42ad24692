"""A recording's Foxglove channels alone, in a file of their own (`lunarfleet replay FILE --foxglove OUT.mcap`).

A recording made now carries these channels already, beside the wire's; this export rebuilds
them from the wire messages (`radio.foxglove_channels`, the same conversion the recorder and the
live viewer use), for older recordings and for a small file to share: /map, /scene, /decision,
/values, /response, /events.
"""
from __future__ import annotations

from pathlib import Path

import foxglove

from radio.foxglove_channels import FoxgloveView, topic
from radio.mcap_reader import Recording


def export(rec: Recording, out: Path) -> int:
    """Write the Foxglove view of rec's wire messages to out; returns the number of messages written."""
    out.parent.mkdir(parents=True, exist_ok=True)
    view = FoxgloveView(rec.keys("lunar/replay"))
    n = 0
    with foxglove.open_mcap(str(out), allow_overwrite=True, context=(ctx := foxglove.Context())):
        channels: dict[str, foxglove.Channel] = {}
        for m in sorted(rec.wire_messages(), key=lambda m: m.log_time):
            for name, payload in view.feed(rec.topic(m), m.data, m.log_time):
                if name not in channels:
                    t = topic(name)
                    channels[name] = foxglove.Channel(name, schema=t.schema, message_encoding=t.message_encoding, context=ctx)
                channels[name].log(payload, log_time=m.log_time)
                n += 1
    return n
