"""Pairing the cameras' frames by capture time, and reading every source in its own thread.

``FramePairer`` pairs the cameras' frames by capture time: frames whose stamps differ by at most
``vision.pair_tolerance_s`` form one set; a camera with no frame in time leaves an empty slot
(``Frame.image is None`` with the reason in ``Frame.error``), so a dead camera never stalls the
other. ``FrameSetReader`` reads every source (``nsblab.vision.sources``) in its own thread and
hands out paired sets.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Sequence

from nsblab.vision.sources import CameraSource, Frame


class FramePairer:
    """Groups the cameras' frames into sets whose capture stamps agree within a tolerance.

    The anchor of the next set is the oldest unconsumed frame. Each other camera contributes its
    frame nearest the anchor if within ``tolerance_s``; a camera that cannot (its next frame is
    already later than the anchor plus the tolerance, or nothing arrived within ``max_wait_s`` of
    wall time) gets an empty slot. Pure bookkeeping with an explicit clock, so it is testable.
    """

    def __init__(self, camera_ids: Sequence[str], tolerance_s: float, max_wait_s: float) -> None:
        self.camera_ids = list(camera_ids)
        self.tolerance_s = tolerance_s
        self.max_wait_s = max_wait_s
        self._pending: dict[str, list[tuple[Frame, float]]] = {c: [] for c in self.camera_ids}

    def add(self, frame: Frame, now: float) -> None:
        """A frame arrived at wall time ``now`` (s)."""
        if frame.camera_id not in self._pending:
            raise KeyError(f"frame from unknown camera {frame.camera_id!r}")
        self._pending[frame.camera_id].append((frame, now))
        self._pending[frame.camera_id].sort(key=lambda item: item[0].stamp)

    def pop(self, now: float) -> list[Frame] | None:
        """The next complete (or given-up-on) set, in camera order; None when it must wait."""
        heads = [(c, q[0]) for c, q in self._pending.items() if q]
        if not heads:
            return None
        anchor_cam, (anchor, arrived) = min(heads, key=lambda h: h[1][0].stamp)
        chosen: dict[str, Frame | None] = {}
        waiting = False
        for cam in self.camera_ids:
            if cam == anchor_cam:
                chosen[cam] = anchor
                continue
            match = self._partner(cam, anchor.stamp)
            if match is not None:
                chosen[cam] = match
            elif any(f.stamp > anchor.stamp + self.tolerance_s for f, _ in self._pending[cam]):
                chosen[cam] = None  # this camera skipped the instant: it will never match
            else:
                waiting = True
                chosen[cam] = None
        if waiting and now - arrived < self.max_wait_s:
            return None
        return self._consume(chosen, anchor.stamp)

    def pop_latest(self, now: float) -> tuple[list[Frame] | None, int]:
        """The newest set available now, and how many older sets were skipped to reach it."""
        latest, skipped = None, -1
        while (frames := self.pop(now)) is not None:
            latest, skipped = frames, skipped + 1
        return latest, max(skipped, 0)

    def _partner(self, cam: str, stamp: float) -> Frame | None:
        candidates = [f for f, _ in self._pending[cam] if abs(f.stamp - stamp) <= self.tolerance_s]
        return min(candidates, key=lambda f: abs(f.stamp - stamp)) if candidates else None

    def _consume(self, chosen: dict[str, Frame | None], stamp: float) -> list[Frame]:
        out = []
        for cam in self.camera_ids:
            frame = chosen[cam]
            if frame is not None:
                self._pending[cam] = [
                    (f, t) for f, t in self._pending[cam] if f.stamp > frame.stamp
                ]
                out.append(frame)
            else:
                # Older frames can no longer pair with anything: drop them with the anchor's time.
                self._pending[cam] = [(f, t) for f, t in self._pending[cam] if f.stamp > stamp]
                out.append(Frame(cam, stamp, None, error="no frame within the pairing tolerance"))
        return out


class FrameSetReader:
    """Reads every source in its own thread and hands out frame sets paired by capture time.

    ``next_set(timeout)`` returns the newest complete set (older ones are skipped and counted in
    ``skipped``, so a slow consumer gets fresh frames rather than a growing lag), or None if no set
    is ready in time. A source that ends or fails stops its thread; the other cameras go on.
    """

    def __init__(
        self,
        sources: Sequence[CameraSource],
        tolerance_s: float,
        max_wait_s: float = 0.1,
        poll_s: float = 0.2,
    ) -> None:
        self.sources = list(sources)
        self.pairer = FramePairer([s.camera_id for s in self.sources], tolerance_s, max_wait_s)
        self.poll_s = poll_s
        self.skipped = 0
        self.errors: dict[str, str] = {}
        self._inbox: queue.Queue[Frame] = queue.Queue()
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._run, args=(s,), name=f"camera-{s.camera_id}", daemon=True)
            for s in self.sources
        ]

    def start(self) -> FrameSetReader:
        for thread in self._threads:
            thread.start()
        return self

    def _run(self, source: CameraSource) -> None:
        while not self._stop.is_set():
            try:
                frame = source.read(timeout=self.poll_s)
            except Exception as exc:  # a broken device must not take the other camera down
                self.errors[source.camera_id] = f"{type(exc).__name__}: {exc}"
                return
            if frame is None:
                if source.ended:
                    return
                self._stop.wait(0.002)  # nothing yet: do not spin
                continue
            self._inbox.put(frame)

    @property
    def alive(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def next_set(self, timeout: float | None = None) -> list[Frame] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._drain()
            frames, skipped = self.pairer.pop_latest(time.monotonic())
            if frames is not None:
                self.skipped += skipped
                return frames
            if not self.alive and self._inbox.empty():
                frames = self.pairer.pop(float("inf"))  # flush what the ended streams left
                return frames
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            wait = 0.005 if remaining is None else min(0.005, remaining)
            try:
                frame = self._inbox.get(timeout=wait)
            except queue.Empty:
                continue
            self.pairer.add(frame, time.monotonic())

    def _drain(self) -> None:
        while True:
            try:
                frame = self._inbox.get_nowait()
            except queue.Empty:
                return
            self.pairer.add(frame, time.monotonic())

    def stop(self) -> None:
        self._stop.set()
        for source in self.sources:
            source.close()
        for thread in self._threads:
            thread.join(timeout=1.0)

    def __enter__(self) -> FrameSetReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
