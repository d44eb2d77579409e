"""Record every message of a lab (``nsblab/{lab}/**``) into an MCAP file.

``Recorder(lab, bus, path, frames=False)`` subscribes to the lab's whole key space on ``bus``'s
session; ``start()`` begins, ``close()`` stops, finishes the file (summary and indexes, so it is
readable) and returns the messages written per kind. The Zenoh callback only stamps the receive
time and queues the bytes; a writer thread validates (``decode``), converts and writes, so a
slow disk or a zstd chunk never holds up Zenoh. The file layout is in ``fileformat``.

- a payload that is not a valid message is **counted, not written** (``invalid`` per key, the
  first error of each key logged and kept in the file's ``nsblab.counts`` metadata);
- camera frames are skipped (counted in ``frames_skipped``) unless ``frames=True``, when they
  are written as ``foxglove.CompressedImage`` records;
- liveliness tokens and mission queries are not samples and are not recorded.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import IO, Any

import zenoh
from mcap.writer import CompressionType, Writer

from nsblab.bus.messages import FRAME_MAGIC, CameraFrame, Message, MessageError, decode
from nsblab.bus.session import Bus
from nsblab.config import Lab
from nsblab.errors import UserError
from nsblab.lifecycle import stop_on_signals
from nsblab.recording.fileformat import (
    LAB_ATTACHMENT,
    META_COUNTS,
    META_RUN,
    NS,
    camera_record,
    schema_data,
    schema_name,
)

log = logging.getLogger("nsblab.recording")

_STOP = None  # queue sentinel
_SEQUENCE_MASK = 0xFFFF_FFFF  # MCAP's sequence is 32 bits


class Recorder:
    """Writes what arrives on ``nsblab/{lab}/**`` to ``path`` (see the module docstring)."""

    def __init__(self, lab: Lab, bus: Bus, path: str | Path, frames: bool = False) -> None:
        self.lab = lab
        self.path = Path(path)
        self.frames = frames
        self._session = bus.session
        self._key = bus.keys.everything
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self.written: Counter[str] = Counter()
        self.invalid: Counter[str] = Counter()
        self.first_errors: dict[str, str] = {}
        self.frames_skipped = 0
        self._subscriber: Any = None
        self._thread: threading.Thread | None = None
        self._stream: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._failure: BaseException | None = None
        self._closed: dict[str, int] | None = None

    # --- life cycle -----------------------------------------------------------------------

    def start(self) -> Recorder:
        """Open the file, write the header, the lab and start listening."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream = self.path.open("wb")
        except OSError as exc:
            raise UserError(f"{self.path}: cannot write the recording: {exc.strerror}") from None
        writer = Writer(self._stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="nsblab")
        now = time.time_ns()
        writer.add_attachment(
            create_time=now,
            log_time=now,
            name=LAB_ATTACHMENT,
            media_type="application/json",
            data=json.dumps(self.lab.model_dump(mode="json")).encode(),
        )
        writer.add_metadata(
            META_RUN, {"lab": self.lab.lab, "frames": str(self.frames).lower(), "format": "1"}
        )
        self._writer = writer
        self._thread = threading.Thread(target=self._write_loop, name="recorder", daemon=True)
        self._thread.start()
        self._subscriber = self._session.declare_subscriber(self._key, self._on_sample)
        return self

    def close(self) -> dict[str, int]:
        """Stop listening, write what is queued, finish the file; messages written per kind.

        Safe to call twice. UserError if writing failed (disk full…): the file is then partial.
        """
        if self._closed is not None:
            return self._closed
        if self._subscriber is not None:
            # A closed session has undeclared it already: nothing more arrives anyway.
            with contextlib.suppress(zenoh.ZError):
                self._subscriber.undeclare()
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
        if self._writer is not None and self._failure is None:
            self._writer.add_metadata(META_COUNTS, self._counts_metadata())
            self._writer.finish()
        if self._stream is not None:
            self._stream.close()
        self._closed = self.counts()
        if self._failure is not None:
            raise UserError(f"{self.path}: recording failed: {self._failure}")
        return self._closed

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def counts(self) -> dict[str, int]:
        """Messages written so far, per kind."""
        with self._lock:
            return dict(self.written)

    # --- receiving --------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        received = time.time_ns()
        try:
            payload = sample.payload.to_bytes()
            if not self.frames and payload.startswith(FRAME_MAGIC):
                with self._lock:
                    self.frames_skipped += 1
                return
            self._queue.put((str(sample.key_expr), payload, received))
        except Exception:  # never raise into Zenoh's thread
            log.exception("recorder: cannot queue a sample on %s", sample.key_expr)

    def _write_loop(self) -> None:
        while (item := self._queue.get()) is not _STOP:
            if self._failure is not None:
                continue  # drain: the file cannot take more
            key, payload, received = item
            try:
                self._write(key, payload, received)
            except Exception as exc:  # the disk, not the message: stop writing, report on close
                self._failure = exc
                log.exception("recorder: writing %s failed", self.path)

    def _write(self, key: str, payload: bytes, received: int) -> None:
        try:
            message = decode(payload)
        except MessageError as exc:
            self._count_invalid(key, str(exc))
            return
        assert self._writer is not None
        data = camera_record(message) if isinstance(message, CameraFrame) else payload
        self._writer.add_message(
            channel_id=self._channel(key, message.KIND),
            log_time=received,
            publish_time=_publish_time(message, received),
            data=data,
            sequence=int(getattr(message, "seq", 0)) & _SEQUENCE_MASK,
        )
        with self._lock:
            self.written[message.KIND] += 1

    def _channel(self, key: str, kind: str) -> int:
        """The channel of a key; a key carrying two kinds gets one channel per kind."""
        topic_kind = f"{key}\0{kind}"
        channel = self._channels.get(topic_kind)
        if channel is None:
            assert self._writer is not None
            schema = self._schemas.get(kind)
            if schema is None:
                schema = self._writer.register_schema(
                    name=schema_name(kind), encoding="jsonschema", data=schema_data(kind)
                )
                self._schemas[kind] = schema
            channel = self._writer.register_channel(
                topic=key, message_encoding="json", schema_id=schema, metadata={"kind": kind}
            )
            self._channels[topic_kind] = channel
        return channel

    def _count_invalid(self, key: str, error: str) -> None:
        with self._lock:
            self.invalid[key] += 1
            first = key not in self.first_errors
            if first:
                self.first_errors[key] = error
        if first:
            log.warning("recorder: invalid message on %s not recorded: %s", key, error)

    def _counts_metadata(self) -> dict[str, str]:
        with self._lock:
            return {
                "written": json.dumps(dict(self.written)),
                "invalid": json.dumps(dict(self.invalid)),
                "first_errors": json.dumps(self.first_errors),
                "frames_skipped": json.dumps(self.frames_skipped),
            }


def _publish_time(message: Message, received: int) -> int:
    stamp = getattr(message, "stamp", 0.0)
    return round(stamp * NS) if stamp > 0 else received


def record_command(
    lab: Lab, out: Path, frames: bool, duration_s: float | None, overrides: dict[str, Any]
) -> int:
    """``nsblab record``: record until SIGINT/SIGTERM or ``duration_s``, then finish the file."""

    stop = threading.Event()
    with Bus(lab, f"recorder-{os.getpid()}", **overrides) as bus:
        recorder = Recorder(lab, bus, out, frames=frames).start()
        stop_on_signals(stop)  # from here on a signal finishes the file
        print(f"recording {bus.keys.everything} to {out} (Ctrl-C stops)", file=sys.stderr)
        try:
            stop.wait(duration_s)
        finally:
            counts = recorder.close()
    print(describe(out, counts, recorder))
    return 0


def describe(out: Path, counts: dict[str, int], recorder: Recorder) -> str:
    """One line on what a recording holds."""
    kinds = ", ".join(f"{kind} {n}" for kind, n in sorted(counts.items())) or "nothing"
    line = f"{out}: {sum(counts.values())} messages ({kinds})"
    if recorder.invalid:
        line += f"; {sum(recorder.invalid.values())} invalid not recorded"
    if recorder.frames_skipped:
        line += f"; {recorder.frames_skipped} camera frames skipped (--frames keeps them)"
    return line
