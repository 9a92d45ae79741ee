"""Camera frames on disk: video chapters and image folders round trip, odd sizes, damaged
files, calibration files."""

from __future__ import annotations

import numpy as np
import pytest

from tunnelgraph.cameras import FisheyeCamera, PinholeCamera
from tunnelgraph.errors import SurveyFormatError
from tunnelgraph.io.media import (
    index_media,
    read_calibration,
    read_frames,
    write_calibration,
    write_chapter,
    write_image,
)


def _frames(n, h=48, w=64, seed=0):
    """Smooth frames (a colour gradient with a moving bright square): distinct, compressible."""
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for k in range(n):
        f = np.stack([2 * xx + seed * 40, 3 * yy, xx + yy], axis=-1) % 200
        f[10:20, 2 * k + 5 : 2 * k + 15] = 250
        out.append(f.astype(np.uint8))
    return out


@pytest.mark.parametrize("codec,ext", [("mjpg", ".avi"), ("mp4v", ".mp4")])
def test_chapters_are_one_sequence(tmp_path, codec, ext):
    a, b = _frames(5), _frames(7, seed=1)
    write_chapter(tmp_path / f"c0{ext}", a, 30.0, codec)
    write_chapter(tmp_path / f"c1{ext}", b, 30.0, codec)
    ix = index_media(tmp_path)
    assert ix.count == 12 and [p.first for p in ix.parts] == [0, 5]
    got = list(read_frames(ix, 3, 9))  # across the chapter boundary
    assert len(got) == 6
    want = a[3:] + b[:4]
    tol = 4 if codec == "mjpg" else 12  # lossy codecs: mean abs error in DN
    for g, w, other in zip(got, want, want[1:] + want[:1], strict=True):
        assert g.shape == w.shape
        assert np.mean(np.abs(g.astype(int) - w)) < tol
        assert np.mean(np.abs(g.astype(int) - other)) > np.mean(np.abs(g.astype(int) - w))


def test_odd_sizes_are_padded_by_one(tmp_path):
    f = [np.full((45, 63, 3), 100, np.uint8)] * 3
    write_chapter(tmp_path / "c.avi", f, 30.0)
    img = next(read_frames(index_media(tmp_path / "c.avi"), 0, 1))
    assert img.shape == (46, 64, 3)


def test_image_folder_and_errors(tmp_path):
    for k, f in enumerate(_frames(3)):
        write_image(tmp_path / f"{k:03d}.png", f)
    ix = index_media(tmp_path)
    assert ix.count == 3
    assert np.array_equal(next(read_frames(ix, 2, 3)), _frames(3)[2])  # PNG is lossless
    (tmp_path / "001.png").write_bytes(b"not an image")
    with pytest.raises(SurveyFormatError, match="001.png"):
        list(read_frames(ix, 0, 3))
    write_chapter(tmp_path / "x.avi", _frames(2), 30.0)
    with pytest.raises(SurveyFormatError, match="both videos and images"):
        index_media(tmp_path)
    with pytest.raises(SurveyFormatError, match="not found"):
        index_media(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SurveyFormatError, match="no video or image"):
        index_media(empty)


def test_truncated_video_names_the_file(tmp_path):
    write_chapter(tmp_path / "c.avi", _frames(30, 240, 320), 30.0)
    ix = index_media(tmp_path / "c.avi")
    data = (tmp_path / "c.avi").read_bytes()
    (tmp_path / "c.avi").write_bytes(data[: len(data) // 3])
    with pytest.raises(SurveyFormatError, match="c.avi"):
        list(read_frames(ix, 0, 30))


def test_calibration_round_trip_and_errors(tmp_path):
    fe = FisheyeCamera(1440, 1440, 351.2, 351.2, 719.5, 719.25, (0.012, -0.0025, 0.0, 0.001), 235)
    ph = PinholeCamera(1360, 765, 810.0, 810.5, 679.5, 382.0, (-0.09, 0.07, 0.001, 0.0, 0.0))
    write_calibration(tmp_path / "p.yaml", fe)
    write_calibration(tmp_path / "q.yaml", ph)
    assert read_calibration(tmp_path / "p.yaml", "opencv_fisheye") == fe
    assert read_calibration(tmp_path / "q.yaml", "opencv_pinhole") == ph
    with pytest.raises(SurveyFormatError, match="model: expected opencv_pinhole"):
        read_calibration(tmp_path / "p.yaml", "opencv_pinhole")
    text = (tmp_path / "q.yaml").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("camera_matrix", "camera_matrx"))
    with pytest.raises(SurveyFormatError, match="bad.yaml: camera_matrix: missing"):
        read_calibration(bad, "opencv_pinhole")
    bad.write_text("this is: [not opencv")
    with pytest.raises(SurveyFormatError, match="bad.yaml"):
        read_calibration(bad, "opencv_pinhole")
    with pytest.raises(SurveyFormatError, match="not found"):
        read_calibration(tmp_path / "none.yaml", "opencv_pinhole")
