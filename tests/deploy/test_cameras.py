"""Cameras for real robots: spec parsing, the fake source, and PyAV decoding a real video stream."""

from __future__ import annotations

import time

import numpy as np
import pytest

from chi0.deploy.robots.cameras import FakeCamera, PyAVCamera, open_cameras, parse_camera_spec, parse_device


def test_spec_parsing_and_bad_items():
    assert parse_camera_spec("top=/dev/video0,wrist=fake") == {"top": "/dev/video0", "wrist": "fake"}
    assert parse_camera_spec(None) == {}
    with pytest.raises(ValueError, match="'top'"):
        parse_camera_spec("top")


def test_fake_camera_gives_changing_uint8_frames():
    cams = open_cameras({"top": "fake"})
    a, b = cams["top"].read(), cams["top"].read()
    assert a.dtype == np.uint8 and a.shape == (96, 128, 3) and not np.array_equal(a, b)
    assert isinstance(cams["top"], FakeCamera)


def test_pyav_camera_reads_the_newest_frame_of_a_stream(tmp_path):
    import av

    path = tmp_path / "cam.mp4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(60):
            img = np.full((48, 64, 3), (i * 4) % 256, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    cam = PyAVCamera(str(path))
    try:
        time.sleep(0.3)  # the decoding thread runs ahead; read() never waits
        frame = cam.read()
        assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
        # the file is decoded to its end by now: no new frame comes, as from an unplugged camera
        age = cam.frame_age()
        time.sleep(0.2)
        assert cam.frame_age() >= age + 0.19
        np.testing.assert_array_equal(cam.read(), frame)
    finally:
        cam.close()


def test_missing_device_is_one_line_naming_it():
    with pytest.raises(ValueError, match="/dev/video_nope") as err:
        PyAVCamera("/dev/video_nope")
    assert "\n" not in str(err.value)


def test_device_with_size_and_rate():
    by_id = "/dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_8B2F-video-index0"
    assert parse_device(f"{by_id}@640x480@30") == (by_id, (480, 640), 30)
    assert parse_device(by_id) == (by_id, None, None)
    assert parse_device("/dev/video0@15") == ("/dev/video0", None, 15)
    with pytest.raises(ValueError, match="640by480"):
        parse_device("/dev/video0@640by480")


def test_frozen_fake_camera_repeats_its_frame_and_ages():
    cam = FakeCamera()
    cam.read()
    assert cam.frame_age() == 0.0
    last = cam.read()
    cam.freeze()
    time.sleep(0.05)
    assert np.array_equal(cam.read(), last) and cam.frame_age() >= 0.05
