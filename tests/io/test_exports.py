"""Cloud and pose exports read back by independent readers: laspy, pyproj and a struct parse
for LAS; plyfile and Open3D's tensor reader for PLY; libE57Format (through pye57) for E57."""

import csv
import io
import struct

import numpy as np
import pytest

from tunnelgraph.errors import TunnelgraphError
from tunnelgraph.io.exports import (
    POSES_CSV_HEADER,
    Q1_CRS_NAME,
    crs_wkt,
    las_bytes,
    poses_csv,
    write_e57,
)
from tunnelgraph.io.results import ply_bytes, read_ply, write_solution
from tunnelgraph.records import Solution

N = 400


@pytest.fixture
def cloud():
    """A synthetic cloud: 8 frames of 50 points, every field with distinct values."""
    rng = np.random.default_rng(7)
    frame = np.repeat(np.arange(100, 108), N // 8).astype(np.int64)
    return {
        "points": rng.uniform([-4, -3, 0], [4, 3, 40], (N, 3)).astype(np.float32),
        "cycle": 1 + (frame >= 104),
        "section": 1 + (frame % 4),
        "frame": frame,
        "time": 0.04 * frame + 1e-3,  # survey clock (s): one time per frame
        "intensity": rng.integers(0, 65536, N).astype(np.uint16),
        "extra": {
            "chainage_m": rng.uniform(0, 40, N),  # float64
            "offset_m": rng.normal(0, 3, N).astype(np.float32),
        },
    }


def _las(c, **kw):
    import laspy

    b = las_bytes(c["points"], c["cycle"], c["section"], c["frame"], c["time"], **kw)
    return b, laspy.read(io.BytesIO(b))


def _wkt_vlr(b):
    """The WKT of the LASF_Projection record 2112, found by walking the VLRs with struct."""
    header_size, offset, n_vlr = struct.unpack_from("<HII", b, 94)
    pos, found = header_size, []
    for _ in range(n_vlr):
        user = b[pos + 2 : pos + 18].rstrip(b"\0")
        rid, length = struct.unpack_from("<HH", b, pos + 18)
        if (user, rid) == (b"LASF_Projection", 2112):
            found.append(b[pos + 54 : pos + 54 + length].rstrip(b"\0").decode("utf-8"))
        pos += 54 + length
    assert pos <= offset
    assert len(found) == 1
    return found[0]


def test_las_reads_back_with_laspy(cloud):
    _, las = _las(cloud, intensity=cloud["intensity"], extra=cloud["extra"])
    h = las.header
    assert (str(h.version), h.point_format.id, h.point_count) == ("1.4", 6, N)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    assert np.abs(xyz - cloud["points"]).max() <= 0.5e-4 + 1e-9  # 0.1 mm scale, rounded
    assert np.array_equal(las.gps_time, cloud["time"])
    assert np.array_equal(las.intensity, cloud["intensity"])
    assert np.all(las.return_number == 1) and np.all(las.number_of_returns == 1)
    assert list(h.number_of_points_by_return) == [N] + [0] * 14
    for k in ("cycle", "section", "frame"):
        assert np.array_equal(las[k], cloud[k]), k
    assert list(h.point_format.extra_dimension_names) == [
        "cycle",
        "section",
        "frame",
        "chainage_m",
        "offset_m",
    ]
    assert las.chainage_m.dtype == np.float64 and las.offset_m.dtype == np.float32
    assert np.array_equal(las.chainage_m, cloud["extra"]["chainage_m"])
    assert np.array_equal(las.offset_m, cloud["extra"]["offset_m"])


def test_las_without_intensity_has_zero_intensity_and_the_same_extra_bytes(cloud):
    _, las = _las(cloud)
    assert np.all(las.intensity == 0)
    assert list(las.header.point_format.extra_dimension_names) == ["cycle", "section", "frame"]


def test_las_header_flags_parsed_with_struct(cloud):
    """Global encoding = WKT bit only: GPS week-time bit clear (the survey clock is not
    adjusted standard GPS time), nothing else; legacy counts 0 (format 6 is not legacy)."""
    b, _ = _las(cloud)
    assert b[:4] == b"LASF" and (b[24], b[25]) == (1, 4)
    (encoding,) = struct.unpack_from("<H", b, 6)
    assert encoding == 0b1_0000
    assert struct.unpack_from("<I5I", b, 107) == (0,) * 6
    assert struct.unpack_from("<Q", b, 247)[0] == N
    assert struct.unpack_from("<QQ", b, 255)[:2] == (N, 0)  # points by return 1 and 2


def test_las_wkt_is_a_local_engineering_crs_for_pyproj(cloud):
    import pyproj

    b, las = _las(cloud)
    wkt = _wkt_vlr(b)
    assert wkt.startswith("LOCAL_CS[")  # WKT 1 (OGC 01-009), the dialect LAS 1.4 names
    crs = pyproj.CRS.from_wkt(wkt)
    assert crs.type_name == "Engineering CRS" and crs.name == Q1_CRS_NAME
    assert [a.name for a in crs.axis_info] == ["X", "Y", "Z"]
    assert {a.unit_name for a in crs.axis_info} == {"metre"}
    assert las.header.parse_crs() == crs


def test_las_with_an_epsg_code_carries_that_projected_crs(cloud):
    import pyproj

    utm = dict(cloud, points=cloud["points"].astype(np.float64) + [500_000.0, 5_700_000.0, 80.0])
    b, las = _las(utm, crs="EPSG:25832+7837")
    crs = pyproj.CRS.from_wkt(_wkt_vlr(b))
    assert crs.is_compound and crs.sub_crs_list[0].to_epsg() == 25832
    assert crs.sub_crs_list[1].to_epsg() == 7837
    assert np.abs(las.x - utm["points"][:, 0]).max() <= 0.5e-4 + 1e-6  # mm kept at 5.7e6 m
    b, _ = _las(cloud, crs="EPSG:25832")
    assert pyproj.CRS.from_wkt(_wkt_vlr(b)).to_epsg() == 25832


@pytest.mark.parametrize(
    ("code", "why"),
    [
        ("EPSG:99999", "unknown"),
        ("EPSG:4326", "not a projected"),
        ("EPSG:2263", "foot"),
        ("UTM32", "expected an EPSG code"),
    ],
)
def test_a_bad_crs_is_refused_naming_it(cloud, code, why):
    with pytest.raises(TunnelgraphError, match=why) as err:
        _las(cloud, crs=code)
    assert code in str(err.value)


@pytest.mark.parametrize(
    ("kw", "why"),
    [
        ({"intensity": np.full(N, 70000)}, "0..65535"),
        ({"intensity": np.zeros(N, np.float32)}, "integers"),
        ({"extra": {"frame": np.zeros(N)}}, "'frame'"),
        ({"extra": {"gps_time": np.zeros(N)}}, "'gps_time'"),
        ({"extra": {"chainage_m": np.zeros(N, np.int32)}}, "float32 or float64"),
        ({"extra": {"chainage_m": np.zeros(N - 1)}}, "float32 or float64"),
    ],
)
def test_bad_point_fields_are_refused(cloud, kw, why):
    with pytest.raises(TunnelgraphError, match=why):
        _las(cloud, **kw)


def _ply(tmp_path, c, points=None, **kw):
    p = tmp_path / "cloud.ply"
    pts = c["points"] if points is None else points
    p.write_bytes(ply_bytes(pts, c["cycle"], c["section"], c["frame"], c["time"], **kw))
    return p


def test_ply_reads_back_with_plyfile(tmp_path, cloud):
    import plyfile

    p = _ply(tmp_path, cloud, intensity=cloud["intensity"], extra=cloud["extra"])
    v = plyfile.PlyData.read(str(p))["vertex"]
    types = {prop.name: prop.val_dtype for prop in v.properties}
    assert types == {
        "x": "f4",
        "y": "f4",
        "z": "f4",
        "cycle": "i4",
        "section": "i4",
        "frame": "i4",
        "time": "f8",
        "intensity": "i4",
        "chainage_m": "f8",
        "offset_m": "f4",
    }
    for i, k in enumerate("xyz"):
        assert np.array_equal(v[k], cloud["points"][:, i]), k
    for k in ("cycle", "section", "frame", "time", "intensity"):
        assert np.array_equal(v[k], cloud[k]), k
    for k, a in cloud["extra"].items():
        assert np.array_equal(v[k], a), k


def test_ply_keeps_every_field_in_open3d_tensor_reader(tmp_path, cloud):
    import open3d as o3d

    p = _ply(tmp_path, cloud, intensity=cloud["intensity"], extra=cloud["extra"])
    pc = o3d.t.io.read_point_cloud(str(p))
    got = {k: pc.point[k].numpy() for k in pc.point}
    want = {"cycle", "section", "frame", "time", "intensity", "chainage_m", "offset_m"}
    assert set(got) == {"positions"} | want
    assert np.array_equal(got["positions"], cloud["points"])
    for k in ("cycle", "section", "frame", "time", "intensity"):
        assert np.array_equal(got[k].ravel(), cloud[k]), k
    for k, a in cloud["extra"].items():
        assert got[k].dtype == a.dtype and np.array_equal(got[k].ravel(), a), k
    legacy = o3d.io.read_point_cloud(str(p))  # the legacy reader: positions
    assert np.allclose(np.asarray(legacy.points), cloud["points"], atol=0)


def test_ply_of_float64_points_is_double_and_keeps_projected_millimetres(tmp_path, cloud):
    import open3d as o3d

    utm = cloud["points"].astype(np.float64) + [500_000.0, 5_700_000.0, 80.0]
    p = _ply(tmp_path, cloud, points=utm)
    pc = o3d.t.io.read_point_cloud(str(p))
    assert np.array_equal(pc.point["positions"].numpy(), utm)
    rec = read_ply(p)
    assert rec.dtype["x"] == np.float64 and np.array_equal(rec["y"], utm[:, 1])


def test_read_ply_reads_what_it_writes_and_the_earlier_ushort_files(tmp_path, cloud):
    rec = read_ply(_ply(tmp_path, cloud, extra=cloud["extra"]))
    names = ("x", "y", "z", "cycle", "section", "frame", "time", "chainage_m", "offset_m")
    assert rec.dtype.names == names
    for k in ("cycle", "section", "frame", "time"):
        assert np.array_equal(rec[k], cloud[k]), k
    assert np.array_equal(rec["chainage_m"], cloud["extra"]["chainage_m"])
    # the layout written before: cycle ushort, section and frame uint
    old_fields = [
        ("x", "<f4", "float"),
        ("y", "<f4", "float"),
        ("z", "<f4", "float"),
        ("cycle", "<u2", "ushort"),
        ("section", "<u4", "uint"),
        ("frame", "<u4", "uint"),
        ("time", "<f8", "double"),
    ]
    old = np.zeros(3, [(k, dt) for k, dt, _ in old_fields])
    old["cycle"], old["frame"], old["time"] = [1, 2, 2], [5, 6, 7], [0.1, 0.2, 0.3]
    head = "ply\nformat binary_little_endian 1.0\ncomment x\nelement vertex 3\n"
    head += "".join(f"property {t} {k}\n" for k, _, t in old_fields) + "end_header\n"
    p = tmp_path / "old.ply"
    p.write_bytes(head.encode() + old.tobytes())
    back = read_ply(p)
    assert back.dtype == old.dtype
    assert np.array_equal(back["frame"], [5, 6, 7]) and np.array_equal(back["time"], old["time"])


def test_read_ply_refuses_what_it_cannot_read(tmp_path):
    from tunnelgraph.errors import SurveyFormatError

    for body, why in [
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "binary"),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\n"
            b"end_header\n\0\0\0\0",
            "truncated",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
            b"property list uchar int vertex_indices\nend_header\n",
            "unsupported",
        ),
        (b"not a ply", "not a PLY"),
    ]:
        (tmp_path / "x.ply").write_bytes(body)
        with pytest.raises(SurveyFormatError, match=why):
            read_ply(tmp_path / "x.ply")


def _e57_time_stamps(e, n):
    """`timeStamp` through libE57Format's own reader (pye57's read_scan_raw skips the field)."""
    from pye57 import libe57

    buf = np.empty(n, np.float64)
    bufs = libe57.VectorSourceDestBuffer()
    bufs.append(libe57.SourceDestBuffer(e.image_file, "timeStamp", buf, n, True, True))
    e.get_header(0).points.reader(bufs).read()
    return buf


def test_e57_reads_back_with_pye57(tmp_path, cloud):
    import pye57
    import pyproj

    p = write_e57(tmp_path / "cloud.e57", cloud["points"], cloud["time"], cloud["intensity"])
    e = pye57.E57(str(p))
    try:
        assert e.scan_count == 1
        h = e.get_header(0)
        assert h.point_count == N and h["name"].value() == "tunnelgraph merged cloud"
        assert np.array_equal(h.rotation, [1, 0, 0, 0]) and np.array_equal(h.translation, [0, 0, 0])
        raw = e.read_scan_raw(0, ignore_unsupported_fields=True)
        for i, k in enumerate(("cartesianX", "cartesianY", "cartesianZ")):
            assert np.array_equal(raw[k], cloud["points"][:, i]), k  # float32 -> double exact
        assert np.array_equal(raw["intensity"], cloud["intensity"])
        assert np.array_equal(_e57_time_stamps(e, N), cloud["time"])
        assert set(h.point_fields) == {
            "cartesianX",
            "cartesianY",
            "cartesianZ",
            "cartesianInvalidState",
            "timeStamp",
            "intensity",
        }
        scan = e.read_scan(0, intensity=True)  # pye57's default reader: valid points, posed
        assert np.array_equal(scan["cartesianZ"], cloud["points"][:, 2])
        crs = pyproj.CRS.from_wkt(e.root["coordinateMetadata"].value())
        assert crs.type_name == "Engineering CRS" and crs.name == Q1_CRS_NAME
        assert h.xMaximum == pytest.approx(float(cloud["points"][:, 0].max()))
    finally:
        e.close()


def test_e57_without_intensity_an_epsg_crs_and_same_bytes_for_the_same_cloud(tmp_path, cloud):
    import pye57
    import pyproj

    a = write_e57(tmp_path / "a.e57", cloud["points"], cloud["time"], crs="EPSG:25832")
    b = write_e57(tmp_path / "b.e57", cloud["points"], cloud["time"], crs="EPSG:25832")
    assert a.read_bytes() == b.read_bytes()
    e = pye57.E57(str(a))
    try:
        assert "intensity" not in e.get_header(0).point_fields
        assert pyproj.CRS.from_wkt(e.root["coordinateMetadata"].value()).to_epsg() == 25832
    finally:
        e.close()
    c = write_e57(tmp_path / "c.e57", cloud["points"], cloud["time"] + 1.0, crs="EPSG:25832")
    assert c.read_bytes() != a.read_bytes()


def test_e57_replaces_atomically_and_writes_an_empty_cloud(tmp_path, cloud, monkeypatch):
    import pye57
    from pye57 import libe57

    p = tmp_path / "cloud.e57"
    p.write_bytes(b"old")
    with pytest.raises(TunnelgraphError):
        write_e57(p, cloud["points"], cloud["time"][:-1])
    with monkeypatch.context() as m:  # libE57Format fails half-way: the old file stays
        m.setattr(libe57, "SourceDestBuffer", lambda *a: (_ for _ in ()).throw(OSError("full")))
        with pytest.raises(OSError, match="full"):
            write_e57(p, cloud["points"], cloud["time"])
    assert p.read_bytes() == b"old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cloud.e57"]
    write_e57(p, np.zeros((0, 3), np.float32), np.zeros(0))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cloud.e57"]
    e = pye57.E57(str(p))
    try:
        assert e.get_header(0).point_count == 0
    finally:
        e.close()


def test_poses_csv_appends_extra_columns(cloud):
    from scipy.spatial.transform import Rotation

    k = 4
    poses = np.repeat(np.eye(4)[None], k, axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(np.arange(12).reshape(4, 3) * 0.05).as_matrix()
    poses[:, :3, 3] = np.arange(12).reshape(4, 3) * 1.5
    chain = np.array([0.0, 1.25, np.nan, 3.5])
    text = poses_csv(np.arange(k), np.arange(k) * 0.5, poses, extra={"chainage_m": chain})
    rows = list(csv.DictReader(io.StringIO(text)))
    assert text.splitlines()[0] == POSES_CSV_HEADER + ",chainage_m"
    assert [r["chainage_m"] for r in rows] == ["0.000000", "1.250000", "", "3.500000"]
    q = np.array([[float(r[c]) for c in ("qx", "qy", "qz", "qw")] for r in rows])
    assert np.allclose(Rotation.from_quat(q).as_matrix(), poses[:, :3, :3], atol=1e-8)
    assert np.allclose([[float(r[c]) for c in ("tx", "ty", "tz")] for r in rows], poses[:, :3, 3])
    assert all(r["sigma_x_m"] == "" for r in rows)
    for bad in ({"tx": chain}, {"chainage m": chain}, {"chainage_m": chain[:3]}):
        with pytest.raises(TunnelgraphError):
            poses_csv(np.arange(k), np.arange(k) * 0.5, poses, extra=bad)


def _solution(k=8):
    poses = np.repeat(np.eye(4)[None], k, axis=0)
    poses[:, 2, 3] = np.arange(k) * 0.5
    return Solution("none", np.arange(100, 100 + k), poses, np.eye(4)[None])


def test_write_solution_writes_every_export_and_removes_stale_ones(tmp_path, cloud):
    import laspy
    import pye57

    sol, times = _solution(), np.arange(200) * 0.04 + 1e-3
    cyc, sec = np.ones(200, np.int64), np.arange(200) % 4 + 1
    c = (cloud["points"], cloud["frame"])
    out = tmp_path / "res"
    write_solution(
        out,
        sol,
        times,
        "x: 1\n",
        {},
        c,
        cyc,
        sec,
        las=True,
        e57=True,
        crs="EPSG:25832",
        intensity=cloud["intensity"],
        extra=cloud["extra"],
        pose_extra={"chainage_m": np.arange(8) * 0.5},
    )
    las = laspy.read(out / "cloud.las")
    assert las.header.parse_crs().to_epsg() == 25832
    assert np.array_equal(las.offset_m, cloud["extra"]["offset_m"])
    assert np.array_equal(las.gps_time, times[cloud["frame"]])
    ply = read_ply(out / "cloud.ply")
    assert np.array_equal(ply["intensity"], cloud["intensity"])
    assert np.array_equal(ply["section"], sec[cloud["frame"]])
    e = pye57.E57(str(out / "cloud.e57"))
    try:
        assert np.array_equal(_e57_time_stamps(e, N), times[cloud["frame"]])
    finally:
        e.close()
    assert (out / "poses.csv").read_text().splitlines()[0].endswith(",chainage_m")
    # today's call: PLY only; the LAS and E57 of the earlier call are stale and removed
    write_solution(out, sol, times, "x: 1\n", {}, c, cyc, sec)
    assert not (out / "cloud.las").exists() and not (out / "cloud.e57").exists()
    assert "intensity" not in read_ply(out / "cloud.ply").dtype.names
    write_solution(out, sol, times, "x: 1\n", {})
    assert not (out / "cloud.ply").exists()


def test_write_solution_refuses_a_bad_crs_before_writing_anything(tmp_path, cloud):
    sol, times = _solution(), np.arange(200) * 0.04
    c = (cloud["points"], cloud["frame"])
    with pytest.raises(TunnelgraphError, match="EPSG:99999"):
        write_solution(
            tmp_path / "res",
            sol,
            times,
            "",
            {},
            c,
            np.ones(200),
            np.ones(200),
            las=True,
            crs="EPSG:99999",
        )
    assert not (tmp_path / "res").exists()


def test_crs_wkt_round_trips_through_pyproj():
    import pyproj

    local = pyproj.CRS.from_wkt(crs_wkt(None, "tunnel frame: chainage, offset, height"))
    assert local.name == "tunnel frame: chainage, offset, height"
    assert pyproj.CRS.from_wkt(crs_wkt("epsg:25833")).to_epsg() == 25833
