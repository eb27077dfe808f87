"""Recordings of toolpath streams: record, replay, and replay deterministically (docs/replay.md).

- :mod:`scand.replay.format` — the recording file (JSON Lines: a header, one line a sample with
  its time, encoding and exact payload bytes), re-exported here;
- :mod:`scand.replay.live` — recording a ``{prefix}/toolpath`` stream over Zenoh and publishing
  a recording back with its timing (``scand record``, ``scand replay``);
- :mod:`scand.replay.harness` — replaying a recording through the real daemon and its
  simulators on virtual time, giving the same command stream on every run;
- :mod:`scand.replay.make` — the shipped recordings, made from the built-in scan patterns;
  ``python -m scand.replay`` writes them and their expected command streams.
"""

from scand.replay.format import (
    FORMAT,
    VERSION,
    RecordedSample,
    Recording,
    RecordingError,
    RecordingHeader,
    RecordingWriter,
    decode_sample_line,
    encode_header_line,
    encode_sample_line,
    read_recording,
    replay_offsets,
    write_recording,
)

__all__ = [
    "FORMAT",
    "VERSION",
    "RecordedSample",
    "Recording",
    "RecordingError",
    "RecordingHeader",
    "RecordingWriter",
    "decode_sample_line",
    "encode_header_line",
    "encode_sample_line",
    "read_recording",
    "replay_offsets",
    "write_recording",
]
