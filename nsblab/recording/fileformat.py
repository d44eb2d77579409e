"""The layout of an nsblab MCAP recording, and reading one back with clear errors.

A recording is a standard MCAP file (zstd chunks, summary and indexes) that Foxglove and the
``mcap`` tools open:

- one **channel per key** (topic = the full Zenoh key, e.g. ``nsblab/paper/robot/3/cmd``),
  message encoding ``json``, channel metadata ``{"kind": <message kind>}``;
- one **schema per kind**, encoding ``jsonschema``: ``nsblab.<Class>`` with the message's
  ``json_schema(kind)``; a JSON message is stored byte for byte as it was on the wire;
- **camera frames** (only when recorded with frames) as ``foxglove.CompressedImage`` JSON
  records (``timestamp``, ``frame_id`` = camera id, ``format`` jpeg/png, base64 ``data``) with
  two extra fields, ``seq`` and ``stamp``, so a replay rebuilds the exact binary frame;
- per message: ``log_time`` = when the recorder received it, ``publish_time`` = the message's
  own ``stamp`` (its log time when it has none), ``sequence`` = its ``seq`` (mod 2³²) or 0;
- the attachment ``lab.json``: the lab configuration of the run (so plots need no lab file);
- metadata ``nsblab`` (lab name, whether frames were kept) and, at the end, ``nsblab.counts``:
  messages written per kind and the invalid payloads per key (counted, never written).
"""

from __future__ import annotations

import base64
import io
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader, make_reader
from mcap.records import Channel, Schema
from mcap.records import Message as McapMessage

from nsblab.bus.messages import MESSAGE_TYPES, CameraFrame, Message, decode, json_schema
from nsblab.config import Lab, validate_config
from nsblab.errors import UserError

CAMERA_SCHEMA_NAME = "foxglove.CompressedImage"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # first and last 8 bytes of every MCAP file
LAB_ATTACHMENT = "lab.json"
META_RUN = "nsblab"
META_COUNTS = "nsblab.counts"
NS = 1_000_000_000


class RecordingError(UserError):
    """A file that is not a readable nsblab MCAP recording: names the file and the reason."""


def schema_name(kind: str) -> str:
    """MCAP schema name of a kind: ``nsblab.PoseSet``; camera frames use Foxglove's."""
    if kind == CameraFrame.KIND:
        return CAMERA_SCHEMA_NAME
    return f"nsblab.{MESSAGE_TYPES[kind].__name__}"


def schema_data(kind: str) -> bytes:
    """The JSON Schema stored for a kind (UTF-8 JSON), self-contained: no ``$ref``."""
    schema = camera_record_schema() if kind == CameraFrame.KIND else inline_refs(json_schema(kind))
    return json.dumps(schema, separators=(",", ":")).encode()


def inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """The schema with each ``{"$ref": "#/$defs/X"}`` replaced by X itself and ``$defs`` gone:
    viewers that do not follow references still see every nested field (our models are not
    recursive, so this ends)."""
    defs = schema.get("$defs", {})

    def resolve(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                rest = {k: v for k, v in node.items() if k != "$ref"}
                return {**resolve(defs[ref.removeprefix("#/$defs/")]), **resolve(rest)}
            return {k: resolve(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [resolve(v) for v in node]
        return node

    return resolve(schema)


def camera_record_schema() -> dict[str, Any]:
    """``foxglove.CompressedImage`` (JSON encoding), plus nsblab's ``seq`` and ``stamp``."""
    return {
        "title": CAMERA_SCHEMA_NAME,
        "description": "A compressed image (nsblab camera frame)",
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "title": "time",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
                },
                "description": "capture time of the image",
            },
            "frame_id": {"type": "string", "description": "camera id"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string", "enum": ["jpeg", "png"]},
            "seq": {"type": "integer", "minimum": 0, "description": "nsblab frame counter"},
            "stamp": {"type": "number", "minimum": 0, "description": "capture time, Unix s"},
        },
        "required": ["timestamp", "frame_id", "data", "format", "seq", "stamp"],
    }


def camera_record(frame: CameraFrame) -> bytes:
    """A frame as its ``foxglove.CompressedImage`` JSON record."""
    ns = round(frame.stamp * NS)
    record = {
        "timestamp": {"sec": ns // NS, "nsec": ns % NS},
        "frame_id": frame.camera,
        "data": base64.b64encode(frame.data).decode(),
        "format": frame.encoding,
        "seq": frame.seq,
        "stamp": frame.stamp,
    }
    return json.dumps(record, separators=(",", ":")).encode()


def frame_from_record(data: bytes) -> CameraFrame:
    """The camera frame of a recorded ``foxglove.CompressedImage`` record (inverse of above)."""
    record = json.loads(data)
    return CameraFrame(
        camera=record["frame_id"],
        seq=record["seq"],
        stamp=record["stamp"],
        encoding=record["format"],
        data=base64.b64decode(record["data"], validate=True),
    )


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded message: its key, kind, times (ns) and the stored bytes."""

    key: str
    kind: str
    log_time: int
    publish_time: int
    data: bytes

    def message(self) -> Message:
        """The decoded message (MessageError if it does not validate)."""
        if self.kind == CameraFrame.KIND:
            return frame_from_record(self.data)
        return decode(self.data)

    def wire_payload(self) -> bytes:
        """The payload as it was on Zenoh (a camera record becomes its binary frame again)."""
        if self.kind == CameraFrame.KIND:
            return frame_from_record(self.data).encode()
        return self.data


@dataclass
class Recording:
    """An opened recording: its lab (when attached), channels, counts and messages."""

    path: Path
    lab: Lab | None
    lab_name: str | None
    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    message_count: int
    start_ns: int
    end_ns: int
    counts: dict[str, Any] = field(default_factory=dict)
    _stream: IO[bytes] | None = None

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / NS

    def topics(self) -> list[str]:
        return sorted(c.topic for c in self.channels.values())

    def messages(self, topics: list[str] | None = None) -> Iterator[RecordedMessage]:
        """Messages in log-time order (optionally only on ``topics``); RecordingError if the
        file turns out to be damaged inside."""
        assert self._stream is not None
        try:
            self._stream.seek(0)
            reader = SeekingReader(self._stream, validate_crcs=True)
            for _schema, channel, message in reader.iter_messages(topics=topics):
                yield _recorded(channel, message)
        except Exception as exc:  # only the reader's: CRC, decompression, record framing…
            raise RecordingError(f"{self.path}: damaged recording: {_reason(exc)}") from None

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _recorded(channel: Channel, message: McapMessage) -> RecordedMessage:
    return RecordedMessage(
        key=channel.topic,
        kind=channel.metadata.get("kind", ""),
        log_time=message.log_time,
        publish_time=message.publish_time,
        data=message.data,
    )


def open_recording(path: str | Path) -> Recording:
    """Open a recording and read its summary; RecordingError (one line) if it is not one."""
    path = Path(path)
    try:
        stream = path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from None
    try:
        _check_magic(path, stream)
        return _read_summary(path, stream)
    except RecordingError:
        stream.close()
        raise
    except (McapError, struct.error, ValueError, EOFError, KeyError) as exc:
        stream.close()
        raise RecordingError(f"{path}: not a readable MCAP recording: {_reason(exc)}") from None


def _check_magic(path: Path, stream: IO[bytes]) -> None:
    """An MCAP file starts and ends with the magic; a missing end is a truncated file."""
    head = stream.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    stream.seek(-len(MCAP_MAGIC), io.SEEK_END)
    if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        raise RecordingError(
            f"{path}: truncated MCAP file (no footer: the recorder did not finish it)"
        )
    stream.seek(0)


def _read_summary(path: Path, stream: IO[bytes]) -> Recording:
    reader = make_reader(stream, validate_crcs=True)
    summary = reader.get_summary()
    if summary is None or summary.statistics is None:
        raise RecordingError(
            f"{path}: MCAP file without summary (truncated, or not finished by its recorder)"
        )
    stats = summary.statistics
    run: dict[str, str] = {}
    counts: dict[str, Any] = {}
    for meta in reader.iter_metadata():
        if meta.name == META_RUN:
            run = dict(meta.metadata)
        elif meta.name == META_COUNTS:
            counts = {k: json.loads(v) for k, v in meta.metadata.items()}
    lab = None
    for attachment in reader.iter_attachments():
        if attachment.name == LAB_ATTACHMENT:
            data = json.loads(attachment.data)
            lab = validate_config(data, source=f"{path.name}:{LAB_ATTACHMENT}")
    return Recording(
        path=path,
        lab=lab,
        lab_name=run.get("lab") or (lab.lab if lab else None),
        channels=dict(summary.channels),
        schemas=dict(summary.schemas),
        message_count=stats.message_count,
        start_ns=stats.message_start_time,
        end_ns=stats.message_end_time,
        counts=counts,
        _stream=stream,
    )


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
