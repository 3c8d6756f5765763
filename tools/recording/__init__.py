"""Recording: the run's MCAP file (format, writer, fast reader, recovery), the recorder process, synthetic runs,
the python-can plugins and the export to other CAN tools.

The package is the MCAP layer's API (`from tools import recording as ml`): the names below are those of
format, decoder, writer, reader and recovery. The recorder, synth, can_io and export modules are imported
by name; `bsm-hil` builds its parser from tools.commands without importing any of this.

Why the names are looked up lazily (PEP 562 `__getattr__`): importing any submodule runs this file first, and
the recorder's two processes need none of the reader and recovery side (numpy, mcap, python-can's io). Eagerly
imported, they cost the receive process ~0.45 s of CPU at every start (~0.02 core of a 20 s run, measured).
"""

from __future__ import annotations

import importlib
from typing import Any

_FORMAT = ("CHUNK_SIZE", "CONTRACT_NAMES", "DECODED_PREFIX", "EVENT_FIELDS", "EVENT_SCHEMA", "LOOP_FIELDS",
           "LOOP_SCHEMA", "MAGIC", "MARGIN_FIELDS", "MARGIN_SCHEMA", "RAW_FIELDS", "RAW_SCHEMA", "SENDERS",
           "STATE_FIELDS", "STATE_SCHEMA", "TOPIC_EVENTS", "TOPIC_LOOP", "TOPIC_MARGINS", "TOPIC_RAW", "TOPIC_STATE",
           "TOPIC_TRUTH", "TRUTH_SCHEMA", "TRUTH_TOPIC_FIELDS", "NumericFormatter", "channel_metadata",
           "decoded_schema", "dlc_to_len", "event_log_json", "json_safe", "len_to_dlc", "raw_frame_json")
_WHERE = {**dict.fromkeys(_FORMAT, "format"), "NODE_CMD_MASK": "decoder", "FrameDecoder": "decoder",
          "ChannelInfo": "reader", "RunLog": "reader", "Table": "reader", "read_run": "reader",
          "RecoverResult": "recovery", "iter_raw_frames": "recovery", "recover": "recovery",
          "FrameTopics": "writer", "McapSink": "writer"}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        if name.startswith("_"):
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        try:  # a submodule used as an attribute (`tools.recording.reader`), as when this file imported them all
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_WHERE})
