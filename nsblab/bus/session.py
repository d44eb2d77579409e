"""The runtime bus of a node: its session (opened from the lab file by ``zenoh_config``) and the
helpers on it.

:class:`Bus` is what a node holds: the session, the lab's keys, a liveliness token
``alive/{node}``, message publishers and decoding subscribers. :class:`Subscriber` decodes every
sample, drops and counts an invalid one (logged once per kind and key) and never lets an
exception reach Zenoh's callback thread.

Work per message is bounded: a payload longer than its kind's bound (``payload_bounds(lab)``,
bytes; a subscription may set its own) is dropped and counted by its length alone, before any
decoding, so a flood of megabyte messages costs a length check each.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, Generic, TypeVar

import zenoh

from nsblab.bus.connection import BusError, open_session
from nsblab.bus.cpu import process_cpu_s, process_wall_s
from nsblab.bus.keys import Keys, check_chunk
from nsblab.bus.messages import FRAME_HEADER, RAW_HEADER, Message, MessageError, NodeStats, decode
from nsblab.config.schema import Lab
from nsblab.errors import UserError

log = logging.getLogger("nsblab.bus")

M = TypeVar("M", bound=Message)


KIB = 1024
SMALL_MESSAGE_BYTES = 4 * KIB  # commands, e-stop, mission, robot state: a few hundred bytes
DEFAULT_MAX_BYTES = 64 * KIB  # a kind without its own bound


def payload_bounds(lab: Lab) -> dict[str, int]:
    """The largest payload (bytes) accepted per message kind in ``lab``.

    Each is several times what a valid message of the lab can reach: a float takes at most 24
    characters in JSON, a text field of 200 characters at most 1200 bytes (``\\u`` escapes), a
    camera id 64. A camera frame may hold the largest camera's raw image (w·h·3 bytes) plus a
    sixteenth (a PNG of noise is 0.2 % larger than raw, a JPEG far smaller) and its header.
    """
    robots = len(lab.robots)
    tasks = len(lab.controller.tasks)
    cameras = max(len(lab.cameras), 2)
    raw = max((c.width * c.height * 3 for c in lab.cameras), default=1280 * 960 * 3)
    small = dict.fromkeys(
        ("wheel_command", "robot_state", "estop", "mission_command", "mission_state", "sim_fault"),
        SMALL_MESSAGE_BYTES,
    )
    return {
        **small,
        "pose_set": KIB + robots * (256 + 128 * cameras),
        "telemetry": 4 * KIB + 256 * tasks + robots * (KIB + 256 * tasks),
        "sim_truth": KIB + 512 * robots,
        "vision_status": 32 * KIB + 256 * cameras + 32 * robots,
        "node_stats": 16 * KIB,
        "camera_frame": raw + raw // 16 + FRAME_HEADER.size + RAW_HEADER.size + 256,
    }


# --- decoding subscriber ----------------------------------------------------------------------


class DropStats:
    """Thread-safe counts of received, dropped (invalid) and handler-failed messages per kind."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.handler_errors: Counter[str] = Counter()
        self._logged: set[tuple[str, str]] = set()

    def snapshot(self, node: str, **cpu: Any) -> NodeStats:
        """The counters as a message; ``cpu``: the NodeStats CPU fields to report with them."""
        with self._lock:
            return NodeStats(
                node=node,
                stamp=time.time(),
                received=dict(self.received),
                dropped=dict(self.dropped),
                handler_errors=dict(self.handler_errors),
                **cpu,
            )

    def count_received(self, kind: str) -> None:
        with self._lock:
            self.received[kind] += 1

    def count_dropped(self, kind: str, key: str, error: MessageError) -> None:
        """Count an invalid message; log the first one of each kind and key only."""
        with self._lock:
            self.dropped[kind] += 1
            first = (kind, key) not in self._logged
            self._logged.add((kind, key))
        if first:
            log.warning(
                "dropped invalid %s on %s: %s (further ones only counted)", kind, key, str(error)
            )

    def count_oversize(self, kind: str, key: str, size: int, bound: int) -> None:
        """Count a payload dropped for its length; log the first one of each key only."""
        with self._lock:
            self.dropped[kind] += 1
            first = ("oversize", key) not in self._logged
            self._logged.add(("oversize", key))
        if first:
            log.warning(
                "dropped %s on %s: %d bytes, over its bound of %d bytes (further ones only "
                "counted)",
                kind,
                key,
                size,
                bound,
            )

    def count_handler_error(self, kind: str, key: str) -> None:
        with self._lock:
            self.handler_errors[kind] += 1
            first = ("handler", key) not in self._logged
            self._logged.add(("handler", key))
        if first:
            log.exception("handler of %s on %s failed (further failures counted only)", kind, key)


class Subscriber(Generic[M]):
    """Decode every sample on ``key`` as ``kind`` and call ``handler(message, key)``.

    A payload over ``max_bytes`` (None: unbounded) is dropped before decoding, and an invalid
    one after; both are counted in ``stats.dropped[kind]``. An exception in the handler is
    counted in ``stats.handler_errors[kind]``. Nothing is raised into Zenoh.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        kind: type[M],
        handler: Callable[[M, str], None],
        stats: DropStats | None = None,
        max_bytes: int | None = None,
    ) -> None:
        self.key = key
        self.kind = kind
        self.stats = stats or DropStats()
        self.max_bytes = max_bytes
        self._handler = handler
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        size = len(sample.payload)
        if self.max_bytes is not None and size > self.max_bytes:
            self.stats.count_oversize(self.kind.KIND, key, size, self.max_bytes)
            return
        try:
            message = decode(sample.payload.to_bytes(), self.kind)
        except MessageError as exc:
            self.stats.count_dropped(self.kind.KIND, key, exc)
            return
        except Exception as exc:  # never raise into Zenoh's thread, whatever arrives
            error = MessageError(self.kind.KIND, "(payload)", str(exc))
            self.stats.count_dropped(self.kind.KIND, key, error)
            return
        self.stats.count_received(self.kind.KIND)
        try:
            self._handler(message, key)
        except Exception:  # a node's bug must not kill the Zenoh thread
            self.stats.count_handler_error(self.kind.KIND, key)

    def close(self) -> None:
        self._subscriber.undeclare()


# --- the node's bus ---------------------------------------------------------------------------


def _undeclare(closer: Callable[[], None], attempts: int = 100) -> None:
    """Undeclare one entity; retry while a callback thread is using it right now.

    A publisher that a subscriber callback is putting on is borrowed on the Rust side, and
    undeclaring it then raises RuntimeError("Already borrowed"): wait for the put to finish.
    """
    for _ in range(attempts):
        try:
            closer()
            return
        except zenoh.ZError:  # already gone with a closed session
            return
        except RuntimeError:
            time.sleep(0.002)
    log.warning("could not undeclare %s (still in use); the session close releases it", closer)


# Per kind: (priority, congestion control, express). Commands and e-stop jump every queue; an
# e-stop is never dropped for congestion, a late wheel command may be (a newer one follows).
# Not express for streams: an express message takes a whole batch slot of the small TX queue,
# and a burst (one command per robot) then loses ~20 % under CPU load; batched, none, and the
# latency is the same (the batch leaves as soon as the TX task runs). Camera frames block rather
# than drop: a raw frame is ~58 batches, and dropping any one loses the whole frame under load;
# the emulator's truth runs in its own thread, so a blocked camera loop only delays frames.
_P, _C = zenoh.Priority, zenoh.CongestionControl
_QOS: dict[str, tuple[zenoh.Priority, zenoh.CongestionControl, bool]] = {
    "estop": (_P.REAL_TIME, _C.BLOCK, True),
    "wheel_command": (_P.REAL_TIME, _C.DROP, False),
    "pose_set": (_P.INTERACTIVE_HIGH, _C.DROP, False),
    "camera_frame": (_P.DATA_HIGH, _C.BLOCK, False),
}
_DEFAULT_QOS = (_P.DATA, _C.DROP, False)


class Publisher:
    """A declared Zenoh publisher for one key that puts encoded messages."""

    def __init__(self, session: zenoh.Session, key: str, kind: str) -> None:
        priority, congestion, express = _QOS.get(kind, _DEFAULT_QOS)
        self.key = key
        self._publisher = session.declare_publisher(
            key, priority=priority, congestion_control=congestion, express=express
        )

    def put(self, message: Message) -> None:
        self._publisher.put(message.encode())

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a subscriber to match this key; True if one does."""
        deadline = time.monotonic() + timeout_s
        while not self._publisher.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def close(self) -> None:
        self._publisher.undeclare()


class Bus:
    """One node's connection to its lab: session, keys, liveliness, publishers, subscribers.

    ``Bus(lab, "driver-1")`` opens the session (overrides as ``zenoh_config``) and declares the
    liveliness token ``alive/driver-1``; ``close()`` (or leaving a ``with``) undeclares
    everything and closes the session, which other nodes see as the token's loss.
    """

    def __init__(self, lab: Lab, node: str, *, announce: bool = True, **overrides: Any) -> None:
        self.lab = lab
        self.node = check_chunk("node name", node)
        self.keys = Keys(lab.lab)
        self.stats = DropStats()
        self.max_bytes = payload_bounds(lab)
        self.session = open_session(lab.zenoh, node=node, **overrides)
        self._closers: list[Callable[[], None]] = []
        self._children: Callable[[], Mapping[str, float | None]] | None = None
        if announce:
            token = self.session.liveliness().declare_token(self.keys.alive(node))
            self._closers.append(token.undeclare)
            self._serve_stats()

    def publisher(self, key: str, kind: type[Message]) -> Publisher:
        """A publisher of ``kind`` messages on ``key`` (QoS chosen by kind)."""
        publisher = Publisher(self.session, key, kind.KIND)
        self._closers.append(publisher.close)
        return publisher

    def put(self, key: str, message: Message) -> None:
        """One-off put (prefer ``publisher`` for periodic traffic)."""
        priority, congestion, express = _QOS.get(message.KIND, _DEFAULT_QOS)
        self.session.put(
            key, message.encode(), priority=priority, congestion_control=congestion, express=express
        )

    def subscribe(
        self,
        key: str,
        kind: type[M],
        handler: Callable[[M, str], None],
        max_bytes: int | None = None,
    ) -> Subscriber[M]:
        """Decoded ``kind`` messages on ``key`` (wildcards allowed) → ``handler(message, key)``.

        Payloads over ``max_bytes`` (default: the kind's bound in ``self.max_bytes``) are
        dropped and counted undecoded.
        """
        bound = self._bound(kind, max_bytes)
        subscriber = Subscriber(self.session, key, kind, handler, self.stats, bound)
        self._closers.append(subscriber.close)
        return subscriber

    def serve(
        self,
        key: str,
        kind: type[M],
        handler: Callable[[M], Message],
        max_bytes: int | None = None,
    ) -> None:
        """Answer queries on ``key``: the payload decoded as ``kind``, the reply ``handler``'s.

        An invalid request, or one over ``max_bytes`` (default: the kind's bound), is counted
        as dropped and answered with an error reply naming the problem; a failing handler is
        counted and answered with an error reply.
        """
        bound = self._bound(kind, max_bytes)

        def answer(query: zenoh.Query) -> None:
            size = 0 if query.payload is None else len(query.payload)
            if size > bound:
                self.stats.count_oversize(kind.KIND, key, size, bound)
                query.reply_err(f"{kind.KIND}: {size} bytes, over its bound of {bound} bytes")
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                request = decode(payload, kind)
            except MessageError as exc:
                self.stats.count_dropped(kind.KIND, key, exc)
                query.reply_err(str(exc))
                return
            try:
                reply = handler(request)
            except (UserError, KeyError, ValueError) as exc:  # a request it refuses, and why
                self.stats.count_dropped(
                    kind.KIND, key, MessageError(kind.KIND, "request", str(exc))
                )
                query.reply_err(f"{kind.KIND}: {exc}")
                return
            except Exception:  # a node's bug must not kill the Zenoh thread
                self.stats.count_handler_error(kind.KIND, key)
                query.reply_err(f"{kind.KIND}: the handler failed")
                return
            query.reply(key, reply.encode())

        def on_query(query: zenoh.Query) -> None:
            try:
                answer(query)
            finally:
                # Final reply now: a reference kept elsewhere (a traceback in a log record)
                # would otherwise leave the asker waiting for its timeout.
                query.drop()

        queryable = self.session.declare_queryable(key, on_query)
        self._closers.append(queryable.undeclare)

    def _bound(self, kind: type[Message], max_bytes: int | None) -> int:
        return (
            max_bytes if max_bytes is not None else self.max_bytes.get(kind.KIND, DEFAULT_MAX_BYTES)
        )

    def request(self, key: str, message: Message, reply_kind: type[M], timeout_s: float = 2.0) -> M:
        """Send ``message`` as a query on ``key`` and return the first reply, decoded.

        BusError when the replier answers with an error or nobody answers within ``timeout_s``;
        MessageError when the reply is not a valid ``reply_kind``.
        """
        for reply in self.session.get(key, payload=message.encode(), timeout=timeout_s):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), reply_kind)
            raise BusError(f"{key}: {reply.err.payload.to_string()}")
        raise BusError(f"{key}: no reply within {timeout_s} s (is its node running?)")

    def wait_queryable(self, key: str, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a queryable on ``key`` to be reachable; True if one is.

        A peer's session opens before its links are up: a query sent at once finds no route.
        """
        querier = self.session.declare_querier(key)
        try:
            deadline = time.monotonic() + timeout_s
            while not querier.matching_status.matching:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.005)
            return True
        finally:
            _undeclare(querier.undeclare)

    def node_stats(self) -> NodeStats:
        """This node's bus counters and CPU as a message (what ``node/{name}/stats`` answers)."""
        return self.stats.snapshot(
            self.node,
            cpu_s=process_cpu_s(),
            wall_s=process_wall_s(),
            children=self._children_cpu(),
        )

    def report_children(self, cpu_of: Callable[[], Mapping[str, float | None]]) -> None:
        """Report ``cpu_of()`` — CPU seconds per helper process of this node, None for one that
        cannot be read — in this node's stats (``children``)."""
        self._children = cpu_of

    def _children_cpu(self) -> dict[str, float]:
        if self._children is None:
            return {}
        try:
            return {k: v for k, v in self._children().items() if v is not None}
        except Exception:  # a stats query must still answer
            log.exception("reading the CPU of this node's helper processes failed")
            return {}

    def stats_of(self, node: str, timeout_s: float = 2.0) -> NodeStats:
        """Ask ``node`` for its bus counters; BusError if it does not answer in time."""
        key = self.keys.stats(node)
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), NodeStats)
            raise BusError(f"{key}: {reply.err.payload.to_string()}")
        raise BusError(f"{key}: no reply within {timeout_s} s (is node {node} running?)")

    def _serve_stats(self) -> None:
        def on_query(query: zenoh.Query) -> None:
            try:
                # On its own key: a query of ``node/*/stats`` gets one reply per node (replies on
                # the query's wildcard itself would be consolidated into one).
                query.reply(key, self.node_stats().encode())
            except Exception:  # never raise into Zenoh's thread
                log.exception("stats query failed")
            finally:
                query.drop()

        key = self.keys.stats(self.node)
        queryable = self.session.declare_queryable(key, on_query)
        self._closers.append(queryable.undeclare)

    def all_stats(self, timeout_s: float = 1.0) -> list[NodeStats]:
        """Every node's stats that answer ``node/*/stats`` within ``timeout_s``; an invalid
        reply is left out."""
        reports = []
        replies = self.session.get(
            self.keys.stats_all, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
        )
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                reports.append(decode(reply.ok.payload.to_bytes(), NodeStats))
            except MessageError:
                continue
        return reports

    def watch_alive(self, handler: Callable[[str, bool], None], history: bool = True) -> None:
        """``handler(node, alive)`` on every node's token appearing (True) or vanishing (False).

        With ``history`` the tokens already alive are reported at once.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                node = self.keys.node(str(sample.key_expr))
                handler(node, sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # never raise into Zenoh's thread
                log.exception("liveliness handler failed on %s", sample.key_expr)

        subscriber = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, on_sample, history=history
        )
        self._closers.append(subscriber.undeclare)

    def close(self) -> None:
        """Undeclare everything (newest first) and close the session; safe to call twice."""
        while self._closers:
            _undeclare(self._closers.pop())
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
