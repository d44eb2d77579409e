"""Camera sources: config strings, file replay, virtual-camera push, pairing by capture time."""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import cv2
import numpy as np
import pytest

from nsblab.config.schema import Camera
from nsblab.errors import UserError
from nsblab.vision.pairing import FramePairer, FrameSetReader
from nsblab.vision.sources import (
    CaptureSource,
    FileSource,
    Frame,
    SimSource,
    open_source,
    read_image,
)


def rig_sources(rig: object, world: object, lock: threading.Lock | None = None) -> list[SimSource]:
    """Pull sources for a ``VirtualCameraRig`` watching ``world``, one per virtual camera.

    A read polls ``rig.frames(world)`` — the rig captures each camera when its period has come
    by ``world.t`` — and hands out this camera's next capture; captures of the other cameras
    wait for their sources. ``lock`` guards the world: hold it too while stepping the world in
    another thread, so a frame never shows a half-updated world.
    """
    lock = lock or threading.Lock()
    pending: dict[str, deque[Frame]] = {}

    def provider_for(camera_id: str) -> Callable[[], Frame | None]:
        def provide() -> Frame | None:
            with lock:
                for frame in rig.frames(world):  # type: ignore[attr-defined]
                    dropped = None if frame.image is not None else "frame dropped"
                    pending.setdefault(frame.camera_id, deque()).append(
                        Frame(frame.camera_id, float(frame.stamp), frame.image, error=dropped)
                    )
                mine = pending.get(camera_id)
                return mine.popleft() if mine else None

        return provide

    ids = [c.camera.id for c in rig.cameras]  # type: ignore[attr-defined]
    return [SimSource(cid, provider=provider_for(cid)) for cid in ids]


def deliver(sources: Sequence[SimSource], frames: Sequence[object]) -> int:
    """Push each frame (e.g. ``VirtualCameraRig.frames(world)``) into its camera's source.

    Frames are matched by ``camera_id``; frames of other cameras are skipped. Returns how many
    were delivered.
    """
    by_id = {s.camera_id: s for s in sources}
    delivered = 0
    for frame in frames:
        source = by_id.get(str(frame.camera_id))  # type: ignore[attr-defined]
        if source is None:
            continue
        image = getattr(frame, "image", None)
        error = getattr(frame, "error", None) or (None if image is not None else "frame dropped")
        source.push(float(frame.stamp), image, error=error)  # type: ignore[attr-defined]
        delivered += 1
    return delivered


def _image(value: int, shape: tuple[int, int] = (24, 32)) -> np.ndarray:
    img = np.zeros((*shape, 3), dtype=np.uint8)
    img[:, :, 1] = value  # the value makes each frame recognisable
    return img


def _write_frames(folder, count: int, prefix: str = "frame-") -> list[str]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(count):
        path = folder / f"{prefix}{k}.png"
        assert cv2.imwrite(str(path), _image(10 * k))
        paths.append(str(path))
    return paths


def _camera(source: str, **kw) -> Camera:
    return Camera(id=kw.pop("id", "left"), source=source, **kw)


# --- config strings -------------------------------------------------------------------------


def test_file_source_replays_a_folder_in_natural_order_with_period_stamps(tmp_path):
    _write_frames(tmp_path / "left", 12)
    source = open_source(_camera("file://left?period=0.1"), base_dir=tmp_path)
    assert isinstance(source, FileSource)
    frames = []
    while (frame := source.read()) is not None:
        frames.append(frame)
    assert [f.origin.rsplit("/", 1)[-1] for f in frames][:3] == [
        "frame-0.png",
        "frame-1.png",
        "frame-2.png",
    ]
    assert [round(f.stamp, 6) for f in frames] == [round(0.1 * k, 6) for k in range(12)]
    assert [int(f.image[0, 0, 1]) for f in frames] == [10 * k for k in range(12)]
    assert source.ended


def test_file_source_glob_mtime_stamps_and_loop(tmp_path):
    paths = _write_frames(tmp_path, 3)
    for k, path in enumerate(paths):
        os.utime(path, (1000.0 + k, 1000.0 + k))
    (tmp_path / "notes.txt").write_text("not an image")
    source = open_source(_camera(f"file://{tmp_path}/frame-*.png?stamp=mtime&loop=1&period=0.5"))
    stamps = [source.read().stamp for _ in range(5)]
    # mtimes, then the second lap continues after the first (3 frames × 0.5 s later)
    assert stamps == [1000.0, 1001.0, 1002.0, 1001.5, 1002.5]
    assert not source.ended


def test_file_source_corrupt_image_is_a_frame_with_an_error(tmp_path):
    _write_frames(tmp_path, 2)
    (tmp_path / "frame-1.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    source = FileSource("left", str(tmp_path))
    first, second = source.read(), source.read()
    assert first.image is not None
    assert second.image is None
    assert "frame-1.png" in second.error and "not a readable image" in second.error
    assert source.read() is None


def test_file_source_errors_name_the_problem(tmp_path):
    with pytest.raises(UserError, match="no images"):
        open_source(_camera(f"file://{tmp_path}/nothing-*.png"))
    _write_frames(tmp_path, 1)
    with pytest.raises(UserError, match=r"unknown file:// option\(s\) \['speed'\]"):
        open_source(_camera(f"file://{tmp_path}?speed=2"))
    with pytest.raises(UserError, match="stamp must be order or mtime"):
        open_source(_camera(f"file://{tmp_path}?stamp=exif"))


def test_unknown_source_string_is_refused():
    with pytest.raises(UserError, match=r"camera left: unknown source 'ftp://cam'"):
        open_source(_camera("ftp://cam"))
    with pytest.raises(UserError, match="sim:// needs a camera name"):
        open_source(_camera("sim://"))


def test_a_device_that_does_not_exist_is_a_user_error():
    with pytest.raises(UserError, match="cannot open source '/dev/video-nsblab-none'"):
        open_source(_camera("/dev/video-nsblab-none"))


def test_capture_source_reads_a_video_stream(tmp_path):
    """cv2.VideoCapture is the backend of devices and URLs; a video file exercises it here."""
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG")
    for k in range(5):
        writer.write(_image(40 * k))
    writer.release()
    source = CaptureSource("left", path)
    frames = []
    while (frame := source.read()) is not None:
        frames.append(frame)
        if len(frames) > 10:
            break
    source.close()
    assert len(frames) == 5
    assert all(f.image.shape == (24, 32, 3) for f in frames)
    assert [f.stamp for f in frames] == sorted(f.stamp for f in frames)
    assert source.read() is None and source.ended


def test_a_live_camera_s_latency_is_taken_off_its_stamps(tmp_path):
    """cameras[].latency_s (exposure → grab) makes the stamp the exposure instant."""
    path = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG")
    writer.write(_image(40))
    writer.release()
    source = CaptureSource("left", path, latency_s=0.08)
    before = time.time()
    frame = source.read()
    after = time.time()
    source.close()
    assert before - 0.08 <= frame.stamp <= after - 0.08


def test_read_image_handles_grey_16_bit_and_garbage(tmp_path):
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((4, 5), 77, np.uint8))
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.full((4, 5), 4000, np.uint16))
    (tmp_path / "bad.png").write_bytes(b"nope")
    assert read_image(grey).shape == (4, 5, 3)
    assert read_image(deep).dtype == np.uint8
    assert read_image(tmp_path / "bad.png") is None
    assert read_image(tmp_path / "missing.png") is None


# --- virtual cameras ------------------------------------------------------------------------


def test_sim_source_push_read_and_bounded_queue():
    source = open_source(_camera("sim://cam-a"))
    assert isinstance(source, SimSource) and source.name == "cam-a"
    assert source.read(timeout=0.01) is None
    for k in range(6):
        source.push(0.07 * k, _image(k))
    # the queue keeps the newest 4; the 2 oldest were dropped and counted
    assert source.dropped == 2
    assert [round(source.read(timeout=0).stamp, 2) for _ in range(4)] == [0.14, 0.21, 0.28, 0.35]
    source.push(1.0, None, error="frame dropped")
    assert source.read(timeout=0).error == "frame dropped"
    source.close()
    assert source.read(timeout=1.0) is None and source.ended


def test_sim_source_wakes_a_waiting_reader():
    source = SimSource("left")
    threading.Timer(0.05, source.push, args=(3.5, _image(1))).start()
    frame = source.read(timeout=2.0)
    assert frame is not None and frame.stamp == 3.5


def test_deliver_routes_rig_frames_by_camera():
    left, right = SimSource("left"), SimSource("right")
    frames = [Frame("right", 0.0, _image(2)), Frame("left", 0.0, _image(1)), Frame("top", 0, None)]
    assert deliver([left, right], frames) == 2
    assert int(left.read(0).image[0, 0, 1]) == 1
    assert int(right.read(0).image[0, 0, 1]) == 2


# --- pairing --------------------------------------------------------------------------------


def test_pairer_pairs_frames_within_tolerance():
    pairer = FramePairer(["left", "right"], tolerance_s=0.035, max_wait_s=0.1)
    pairer.add(Frame("left", 0.00, _image(1)), now=0.0)
    assert pairer.pop(now=0.0) is None  # waits for the right camera
    pairer.add(Frame("right", 0.02, _image(2)), now=0.01)
    pair = pairer.pop(now=0.01)
    assert [f.camera_id for f in pair] == ["left", "right"]
    assert [f.stamp for f in pair] == [0.00, 0.02]
    assert pairer.pop(now=0.01) is None


def test_pairer_leaves_a_slot_empty_for_a_skipped_or_silent_camera():
    pairer = FramePairer(["left", "right"], tolerance_s=0.035, max_wait_s=0.1)
    # right skipped the instant 0.07: its next frame is already too late to pair with it
    pairer.add(Frame("left", 0.07, _image(1)), now=0.0)
    pairer.add(Frame("right", 0.15, _image(2)), now=0.0)
    pair = pairer.pop(now=0.0)
    assert pair[0].stamp == 0.07 and pair[1].image is None
    assert "tolerance" in pair[1].error
    # a silent camera: the set goes out once max_wait has passed
    pairer = FramePairer(["left", "right"], tolerance_s=0.035, max_wait_s=0.1)
    pairer.add(Frame("left", 1.0, _image(1)), now=5.0)
    assert pairer.pop(now=5.05) is None
    alone = pairer.pop(now=5.2)
    assert alone[0].image is not None and alone[1].image is None


def test_pairer_pop_latest_skips_stale_sets():
    pairer = FramePairer(["left", "right"], tolerance_s=0.035, max_wait_s=0.1)
    for k in range(4):
        pairer.add(Frame("left", 0.07 * k, _image(k)), now=0.0)
        pairer.add(Frame("right", 0.07 * k + 0.01, _image(k)), now=0.0)
    latest, skipped = pairer.pop_latest(now=0.0)
    assert skipped == 3
    assert latest[0].stamp == pytest.approx(0.21)
    assert latest[1].stamp == pytest.approx(0.22)


def test_reader_pairs_two_file_replays_concurrently(tmp_path):
    _write_frames(tmp_path / "left", 6)
    _write_frames(tmp_path / "right", 6)
    sources = [
        FileSource("left", str(tmp_path / "left"), period_s=0.07),
        FileSource("right", str(tmp_path / "right"), period_s=0.07, start=0.01),
    ]
    pairs = []
    with FrameSetReader(sources, tolerance_s=0.035) as reader:
        while (frames := reader.next_set(timeout=2.0)) is not None:
            pairs.append(frames)
    # the reader hands the newest set, so a slow consumer may skip some; every set is paired
    assert pairs and pairs[-1][0].stamp == pytest.approx(0.35)
    assert len(pairs) + reader.skipped == 6
    for left, right in pairs:
        assert left.image is not None and right.image is not None
        assert right.stamp - left.stamp == pytest.approx(0.01)
        assert int(left.image[0, 0, 1]) == int(right.image[0, 0, 1])


def test_reader_goes_on_when_one_camera_is_silent():
    left, right = SimSource("left"), SimSource("right")
    reader = FrameSetReader([left, right], tolerance_s=0.035, max_wait_s=0.05).start()
    try:
        t0 = time.monotonic()
        left.push(0.0, _image(1))
        frames = reader.next_set(timeout=2.0)
        assert frames is not None and time.monotonic() - t0 < 1.5
        assert frames[0].image is not None and frames[1].image is None

        # both cameras push from their own threads: pairs come out matched by stamp
        def produce(source: SimSource, offset: float) -> None:
            for k in range(1, 4):
                source.push(0.07 * k + offset, _image(k))
                time.sleep(0.02)

        pushers = ((left, 0.0), (right, 0.005))
        threads = [threading.Thread(target=produce, args=pusher) for pusher in pushers]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        frames = reader.next_set(timeout=2.0)
        assert frames is not None and all(f.image is not None for f in frames)
        assert abs(frames[0].stamp - frames[1].stamp) <= 0.035
    finally:
        reader.stop()
    assert not reader.alive


def test_rig_sources_pull_paired_frames_from_the_virtual_cameras():
    """The virtual camera rig behind sim sources, the world stepped by another thread."""
    from nsblab.config import load_config
    from nsblab.sim_backend.rig import VirtualCameraRig
    from nsblab.sim_backend.world import World

    lab = load_config("paper")
    for camera in lab.cameras:
        camera.width, camera.height = 320, 240  # small frames: this is about plumbing
    world = World(lab)
    lock = threading.Lock()
    stop = threading.Event()

    def run_world() -> None:
        while not stop.is_set():
            with lock:
                world.step(0.01)
            time.sleep(0.002)

    stepper = threading.Thread(target=run_world)
    stepper.start()
    tolerance = lab.vision.pair_tolerance_s
    reader = FrameSetReader(rig_sources(VirtualCameraRig(lab, seed=1), world, lock), tolerance)
    try:
        reader.start()
        sets = [reader.next_set(timeout=5.0) for _ in range(3)]
    finally:
        reader.stop()
        stop.set()
        stepper.join()
    for frames in sets:
        assert [f.camera_id for f in frames] == ["left", "right"]
        assert all(f.image is not None and f.image.shape == (240, 320, 3) for f in frames)
        # the right camera's capture grid starts capture_offset_s after the left's; the world
        # steps 10 ms, so a capture lands on the first step at or after its due time
        skew = frames[1].stamp - frames[0].stamp
        assert abs(skew - lab.cameras[1].capture_offset_s) <= 0.0101
    assert sets[0][0].stamp < sets[1][0].stamp < sets[2][0].stamp


def test_paced_replay_comes_out_in_real_time(tmp_path):
    _write_frames(tmp_path, 4)
    source = open_source(_camera(f"file://{tmp_path}?period=0.03&pace=1"))
    t0 = time.monotonic()
    stamps = [source.read().stamp for _ in range(4)]
    assert time.monotonic() - t0 >= 0.09  # three periods between the first and the last
    assert stamps == pytest.approx([0.0, 0.03, 0.06, 0.09])
