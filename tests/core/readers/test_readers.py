from __future__ import annotations

import csv
import io
import shutil
import struct
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from oscl_core.exceptions import InvalidParameterError, MalformedFileError
from oscl_core.readers import (
    Calib,
    ObjectLabel,
    crop_frame,
    iter_kitti_crops,
    iter_rgbd_dataset,
    points_in_camera_box,
    points_in_tracklet_box,
    read_calib,
    read_kitti_crop_index,
    read_label_2,
    read_pcd,
    read_rgbd_arrays,
    read_rgbd_crop,
    read_tracklets,
    read_velodyne_bin,
    read_xyz_table,
)
from tests.conftest import SHARED

DATA = SHARED / "data"
DRIVE = DATA / "kitti_raw_2011_09_26_drive_0001"
OBJECT = DATA / "kitti_object_sample"
WRGBD = DATA / "wrgbd_samples"
APPLE = WRGBD / "oscl" / "app" / "hmp" / "apple_1_1_1_crop.png"
PCD_DIR = DRIVE / "onlineclust" / "online_clustering" / "app" / "data"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data {path} is not present (../shared/data beside the repo)")
    return path


def drive_xml() -> Path:
    found = sorted(need(DRIVE / "Vote3Deep_lidar").rglob("tracklet_labels.xml"))
    if not found:
        pytest.skip(f"no tracklet_labels.xml under {DRIVE}")
    return found[0]


def png_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def png_header_only(width: int, height: int) -> bytes:
    """A PNG signature and IHDR claiming ``width × height`` 8-bit RGB, and no pixel data."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def write_pcd(
    path: Path, rows: list[str], *, points: int | None = None, data: str = "ascii"
) -> None:
    n = len(rows) if points is None else points
    header = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS x y z intensity",
        "SIZE 4 4 4 4",
        "TYPE F F F F",
        "COUNT 1 1 1 1",
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        f"DATA {data}",
    ]
    path.write_text("\n".join(header + rows) + "\n")


# ----------------------------------------------------------------------------- box tests


def test_tracklet_box_is_bottom_centred_and_rotated_by_its_yaw() -> None:
    # Box 4 m long (x′), 2 m wide (y′), 1.5 m high, bottom centre (10, 0, −1), yaw 90°:
    # in the Velodyne frame its length runs along y.
    box = {"tx": 10.0, "ty": 0.0, "tz": -1.0, "rz": np.pi / 2, "h": 1.5, "w": 2.0, "l": 4.0}
    pts = np.array(
        [
            [10.0, 1.9, -0.5],  # 1.9 m along the length: inside
            [10.9, 0.0, -0.5],  # 0.9 m across: inside
            [11.5, 0.0, -0.5],  # 1.5 m across > w/2: outside (would be inside unrotated)
            [10.0, 0.0, -1.1],  # below the bottom face
            [10.0, 0.0, 0.6],  # above the top (tz + h = 0.5)
            [10.0, 0.0, 0.5],  # exactly on the top face: inclusive
        ]
    )
    assert points_in_tracklet_box(pts, **box).tolist() == [True, True, False, False, False, True]
    unrotated = dict(box, rz=0.0)
    assert points_in_tracklet_box(pts[:3], **unrotated).tolist() == [False, True, True]


def test_tracklet_box_at_45_degrees() -> None:
    s = np.sqrt(0.5)
    pts = np.array([[1.9 * s, 1.9 * s, 0.1], [-0.9 * s, 0.9 * s, 0.1], [1.1 * s, -1.1 * s, 0.1]])
    mask = points_in_tracklet_box(pts, 0.0, 0.0, 0.0, np.pi / 4, h=1.0, w=2.0, l=4.0)
    assert mask.tolist() == [True, True, False]


def camera_calib() -> Calib:
    # Velodyne (x fwd, y left, z up) → camera (x right, y down, z fwd), no offset or rectification.
    tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    return Calib(P2=np.zeros((3, 4)), R0_rect=np.eye(3), Tr_velo_to_cam=tr)


def label(**kw: float) -> ObjectLabel:
    base = {"h": 1.5, "w": 2.0, "l": 4.0, "x": 0.0, "y": 1.0, "z": 10.0, "ry": 0.0}
    base.update(kw)
    return ObjectLabel("Car", 0.0, 0, 0.0, (0.0, 0.0, 1.0, 1.0), **base)


def test_camera_box_spans_y_minus_h_to_y_and_yaws_about_camera_y() -> None:
    calib = camera_calib()
    # Camera (x, y, z) = (−y_v, −z_v, x_v). Box bottom at camera y = 1 (1 m below the sensor).
    cam = np.array(
        [
            [1.9, 0.5, 10.0],  # 1.9 m along x (the length when ry = 0): inside
            [0.0, 0.5, 10.9],  # 0.9 m along z (the width): inside
            [0.0, 0.5, 11.5],  # 1.5 m along z > w/2: outside
            [0.0, 1.1, 10.0],  # below the bottom face (y grows downwards)
            [0.0, -0.6, 10.0],  # above the top (y − h = −0.5)
        ]
    )
    velo = np.stack([cam[:, 2], -cam[:, 0], -cam[:, 1]], axis=1)
    np.testing.assert_allclose(calib.velo_to_rect(velo), cam)
    assert points_in_camera_box(velo, label(), calib).tolist() == [True, True, False, False, False]
    # ry = 90°: the length now runs along camera z.
    turned = points_in_camera_box(velo, label(ry=np.pi / 2), calib).tolist()
    assert turned == [False, True, True, False, False]


def test_dont_care_box_holds_no_point() -> None:
    dont_care = ObjectLabel(
        "DontCare", -1, -1, -10, (1.0, 2.0, 3.0, 4.0), -1, -1, -1, -1000, -1000, -1000, -10
    )
    pts = np.array([[-1000.0, 1000.0, 1000.0], [0.0, 0.0, 0.0]])
    assert not points_in_camera_box(pts, dont_care, camera_calib()).any()


def test_crop_frame_keeps_one_entry_per_visible_tracklet(tmp_path: Path) -> None:
    xml = tmp_path / "t.xml"
    xml.write_text(
        "<boost_serialization><tracklets><count>2</count>"
        + "".join(
            f"<item><objectType>{kind}</objectType><h>1</h><w>1</w><l>1</l>"
            f"<first_frame>{first}</first_frame><poses><count>2</count>"
            + "<item><tx>5</tx><ty>0</ty><tz>0</tz><rx>0</rx><ry>0</ry><rz>0</rz>"
            "<state>1</state><occlusion>0</occlusion><truncation>0</truncation></item>"
            * 2
            + "</poses></item>"
            for kind, first in (("Car", 0), ("Cyclist", 3))
        )
        + "</tracklets></boost_serialization>"
    )
    tracklets = read_tracklets(xml)
    assert [t.frames for t in tracklets] == [range(0, 2), range(3, 5)]
    assert tracklets[1].pose_at(2) is None
    assert tracklets[1].pose_at(4).tolist() == [5, 0, 0, 0, 0, 0]  # type: ignore[union-attr]
    pts = np.array([[5.0, 0.0, 0.5, 0.3], [0.0, 0.0, 0.5, 0.1]], dtype=np.float32)
    (only,) = crop_frame(pts, tracklets, 1)
    assert only[0] == 0
    np.testing.assert_array_equal(only[1], pts[:1])
    assert crop_frame(pts[1:], tracklets, 3)[0][1].shape == (0, 4)
    assert crop_frame(pts, tracklets, 2) == []


# ----------------------------------------------------------------------------- malformed files


def test_velodyne_bin_round_trip_and_bad_size(tmp_path: Path) -> None:
    pts = np.arange(12, dtype=np.float32).reshape(3, 4)
    good = tmp_path / "good.bin"
    pts.tofile(good)
    np.testing.assert_array_equal(read_velodyne_bin(good), pts)
    bad = tmp_path / "x.bin"
    bad.write_bytes(b"\0" * 10)
    with pytest.raises(MalformedFileError, match=r"x\.bin: size 10 bytes is not a multiple of 16"):
        read_velodyne_bin(bad)
    with pytest.raises(MalformedFileError, match=r"missing\.bin: no such file"):
        read_velodyne_bin(tmp_path / "missing.bin")
    np.array([[0, 0, np.nan, 0]], dtype=np.float32).tofile(bad)
    with pytest.raises(MalformedFileError, match=r"x\.bin: row 0 holds NaN"):
        read_velodyne_bin(bad)


def test_pcd_with_and_without_intensity(tmp_path: Path) -> None:
    path = tmp_path / "a.pcd"
    write_pcd(path, ["1 2 3 0.5", "4 5 6 0.25"])
    np.testing.assert_array_equal(read_pcd(path), [[1, 2, 3, 0.5], [4, 5, 6, 0.25]])
    assert read_pcd(path).dtype == np.float32
    # No intensity, a field of COUNT 2 before x: the x, y, z columns are found by offset.
    path.write_text(
        "VERSION 0.7\nFIELDS uv x y z\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 2 1 1 1\n"
        "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n9 9 1 2 3\n"
    )
    np.testing.assert_array_equal(read_pcd(path), [[1, 2, 3]])


def test_truncated_or_binary_pcd_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "scan.pcd"
    write_pcd(path, ["1 2 3 0", "4 5 6 0"], points=3)
    with pytest.raises(MalformedFileError, match=r"scan\.pcd: .*POINTS 3, the body holds 2"):
        read_pcd(path)
    write_pcd(path, ["1 2 3 0", "4 5"])
    with pytest.raises(MalformedFileError, match=r"scan\.pcd: PCD body"):
        read_pcd(path)
    write_pcd(path, ["1 2 3 0"], data="binary")
    with pytest.raises(
        MalformedFileError, match=r"scan\.pcd: PCD DATA 'binary' .* only DATA ascii"
    ):
        read_pcd(path)
    path.write_text("VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(MalformedFileError, match=r"scan\.pcd: PCD header has no DATA"):
        read_pcd(path)


def test_xyz_table(tmp_path: Path) -> None:
    path = tmp_path / "t.pcd"
    path.write_text("1 2 3 4 5 6\n7 8 9 10 11 12\n")
    np.testing.assert_array_equal(read_xyz_table(path), [[1, 2, 3], [7, 8, 9]])
    assert read_xyz_table(path, columns=6).shape == (2, 6)
    with pytest.raises(MalformedFileError, match=r"t\.pcd: the table has 6 columns, 7"):
        read_xyz_table(path, columns=7)
    with pytest.raises(InvalidParameterError):
        read_xyz_table(path, columns=0)
    path.write_text("")
    with pytest.raises(MalformedFileError, match=r"t\.pcd: the table holds no rows"):
        read_xyz_table(path)


def test_tracklet_xml_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "labels.xml"
    path.write_text("<boost_serialization><other/></boost_serialization>")
    with pytest.raises(MalformedFileError, match=r"labels\.xml: no <tracklets> element"):
        read_tracklets(path)
    path.write_text("<tracklets><count>1</count></tracklets>")
    with pytest.raises(
        MalformedFileError, match=r"labels\.xml: <tracklets> says <count>1, holds 0"
    ):
        read_tracklets(path)
    path.write_text("<tracklets><count>1</count><item><objectType>Car</objectType></item>")
    with pytest.raises(MalformedFileError, match=r"labels\.xml: not well-formed XML"):
        read_tracklets(path)
    path.write_text(
        "<tracklets><count>1</count><item><objectType>Car</objectType><h>x</h></item></tracklets>"
    )
    with pytest.raises(MalformedFileError, match=r"labels\.xml: tracklet 0 has no <poses>"):
        read_tracklets(path)


def test_calib_and_label_errors_name_the_file(tmp_path: Path) -> None:
    calib = tmp_path / "000000.txt"
    calib.write_text("P2: " + " ".join(["1"] * 12) + "\nR0_rect: " + " ".join(["0"] * 9) + "\n")
    with pytest.raises(MalformedFileError, match=r"000000\.txt: calibration has no Tr_velo_to_cam"):
        read_calib(calib)
    calib.write_text(calib.read_text() + "Tr_velo_to_cam: 1 2 3\n")
    with pytest.raises(MalformedFileError, match=r"000000\.txt: Tr_velo_to_cam has 3 numbers"):
        read_calib(calib)
    lab = tmp_path / "label.txt"
    lab.write_text("Car 0.00 0 -1.58 587.27 175.34 666.88 250.56 1.56 1.65 3.69 0.34 1.64\n")
    with pytest.raises(MalformedFileError, match=r"label\.txt: line 1 has 13 fields"):
        read_label_2(lab)


# ----------------------------------------------------------------------------- KITTI raw data


def test_drive_0001_tracklets() -> None:
    tracklets = read_tracklets(drive_xml())
    assert len(tracklets) == 15
    assert Counter(t.object_type for t in tracklets) == {"Car": 12, "Cyclist": 2, "Tram": 1}
    # Every (tracklet, frame) pair is one derived crop: 572 poses in all.
    assert sum(len(t.frames) for t in tracklets) == 572
    tram = tracklets[3]
    assert (tram.object_type, tram.frames) == ("Tram", range(0, 108))
    first = tracklets[0]
    assert first.poses.shape == (14, 6)
    assert first.poses.dtype == np.float64
    assert first.pose_at(0)[0] == pytest.approx(25.212516037456261)  # type: ignore[index]
    assert first.pose_at(14) is None
    assert first.states.dtype == np.dtype(np.int64)
    assert first.states[:2].tolist() == [2, 1]
    assert not first.poses.flags.writeable
    assert all(np.all(t.poses[:, 3:5] == 0.0) for t in tracklets)  # rx = ry = 0


def test_extra_tracklet_xml() -> None:
    found = sorted(need(DATA / "kitti_tracklet_xml_extra").rglob("*.xml"))
    tracklets = read_tracklets(found[0])
    assert len(tracklets) == 20
    assert Counter(t.object_type for t in tracklets) == {"Car": 4, "Cyclist": 6, "Pedestrian": 10}


@pytest.mark.parametrize("frame", [0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 107])
def test_cropping_a_scan_reproduces_the_derived_crops(frame: int) -> None:
    scan = read_pcd(need(PCD_DIR / f"kitti.{frame}.pcd"))
    assert scan.shape[1] == 4
    index = {r["tracklet_id"]: r for r in read_kitti_crop_index(DRIVE) if r["frame"] == frame}
    crops = crop_frame(scan, read_tracklets(drive_xml()), frame)
    assert sorted(i for i, _ in crops) == sorted(index)
    for i, pts in crops:
        assert pts.shape[0] == index[i]["n_points"]
        # Same points, same order, bit for bit: the crops were cut from these very scans.
        np.testing.assert_array_equal(pts, read_velodyne_bin(index[i]["path"]))


def test_frame_0_scan_shape() -> None:
    scan = read_pcd(need(PCD_DIR / "kitti.0.pcd"))
    assert scan.shape == (121015, 4)
    assert scan.dtype == np.float32
    np.testing.assert_array_equal(
        scan[0], np.array([78.370003, 8.0780001, 2.8729999, 0], np.float32)
    )


def test_iter_kitti_crops_streams_all_572() -> None:
    need(DRIVE / "derived_object_crops" / "index.csv")
    counts: Counter[str] = Counter()
    n = 0
    for crop, row in zip(iter_kitti_crops(DRIVE), read_kitti_crop_index(DRIVE), strict=True):
        assert crop.points.shape == (row["n_points"], 4)
        assert crop.points.dtype == np.float32
        assert (crop.label, crop.frame, crop.track_id) == (
            row["cls"],
            row["frame"],
            row["tracklet_id"],
        )
        counts[crop.label] += 1
        n += 1
    assert n == 572
    assert counts == {"Car": 352, "Cyclist": 112, "Tram": 108}
    sub = next(iter_kitti_crops(DRIVE / "derived_object_crops"))
    assert sub.source.endswith("0000000000_00_Car.bin")
    assert sub.points.shape == (340, 4)


def test_crop_index_mismatch_is_refused(tmp_path: Path) -> None:
    need(DRIVE / "derived_object_crops" / "index.csv")
    crops = tmp_path / "derived_object_crops"
    crops.mkdir()
    shutil.copy(DRIVE / "derived_object_crops" / "0000000000_00_Car.bin", crops)
    with (DRIVE / "derived_object_crops" / "index.csv").open() as f:
        header, first = next(csv.reader(f)), next(csv.reader(f))
    first[header.index("n_points")] = "341"
    with (crops / "index.csv").open("w", newline="") as f:
        csv.writer(f).writerows([header, first])
    stream = iter_kitti_crops(tmp_path)  # the index alone is fine
    with pytest.raises(MalformedFileError, match=r"0000000000_00_Car\.bin: holds 340 points.*341"):
        next(stream)
    with pytest.raises(MalformedFileError, match=r"elsewhere: neither index\.csv"):
        iter_kitti_crops(tmp_path / "elsewhere")


# ----------------------------------------------------------------------------- KITTI object data


def test_object_sample_boxes_hold_the_indexed_point_counts() -> None:
    index = need(OBJECT / "derived_objects_index.csv")
    with index.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 36
    labels_dir = OBJECT / "Vote3Deep_lidar" / "training" / "label_2"
    calib_dir = OBJECT / "Vote3Deep_lidar" / "data_object_calib" / "training" / "calib"
    got, want = [], []
    for row in rows:
        scan = read_velodyne_bin(OBJECT / row["velodyne_file"])
        lab = read_label_2(labels_dir / f"{row['frame']}.txt")[int(row["label_line"])]
        assert lab.type == row["cls"]
        assert (lab.h, lab.x, lab.ry) == (float(row["h"]), float(row["x_cam"]), float(row["ry"]))
        calib = read_calib(calib_dir / f"{row['frame']}.txt")
        got.append(int(points_in_camera_box(scan, lab, calib).sum()))
        want.append(int(row["n_points_in_box"]))
    assert got == want


def test_label_2_keeps_dont_care_and_calib_shapes() -> None:
    labels = read_label_2(need(OBJECT / "Vote3Deep_lidar" / "training" / "label_2" / "000001.txt"))
    assert [o.type for o in labels] == ["Truck", "Car", "Cyclist"] + ["DontCare"] * 4
    assert labels[0].bbox == (599.41, 156.40, 629.75, 189.25)
    assert labels[2].occluded == 3
    calib = read_calib(
        OBJECT / "Vote3Deep_lidar" / "data_object_calib" / "training" / "calib" / "000001.txt"
    )
    assert (calib.P2.shape, calib.R0_rect.shape, calib.Tr_velo_to_cam.shape) == (
        (3, 4),
        (3, 3),
        (3, 4),
    )
    assert calib.Tr_velo_to_cam[2, 0] == 9.998621e-01
    assert calib.Tr_velo_to_cam[1, 3] == -7.631618e-02


# ----------------------------------------------------------------------------- RGB-D


def test_apple_crop_reads_with_its_dtypes_shapes_and_loc() -> None:
    crop = read_rgbd_crop(need(APPLE), label="apple")
    # 78 pixels wide, 84 high.
    assert crop.rgb.shape == (84, 78, 3)
    assert crop.rgb.dtype == np.dtype(np.uint8)
    assert crop.depth.shape == (84, 78)
    assert crop.depth.dtype == np.dtype(np.uint16)
    assert crop.mask is not None
    assert crop.mask.shape == (84, 78)
    assert crop.mask.dtype == np.dtype(np.bool_)
    assert crop.depth.max() == 1134  # millimetres: the apple is about 0.7 m away
    assert crop.mask.sum() == 3327
    assert crop.loc == (211, 275)  # 0-based (row, col): "276,212" is 1-based column, row
    assert (crop.label, crop.source) == ("apple", str(APPLE))


def test_in_memory_decoding_equals_file_decoding() -> None:
    stem = str(need(APPLE))[: -len("_crop.png")]
    files = [Path(f"{stem}{s}.png").read_bytes() for s in ("_crop", "_depthcrop", "_maskcrop")]
    mem = read_rgbd_arrays(*files, label="apple")
    disk = read_rgbd_crop(APPLE)
    assert mem.source == "<bytes>"
    assert mem.mask is not None
    assert disk.mask is not None
    np.testing.assert_array_equal(mem.rgb, disk.rgb)
    np.testing.assert_array_equal(mem.depth, disk.depth)
    np.testing.assert_array_equal(mem.mask, disk.mask)


def test_dataset_point_cloud_places_the_crop_with_the_first_loc_number_as_column() -> None:
    # Why loc.txt "a,b" is read as (column, row), against the authors' C++ (REFERENCE.md
    # §5.4, §9 item 19): the dataset's own point cloud of apple_1_1_1 has image columns
    # imX in [a, a + W) and rows imY in [b, b + H), every point on the object's mask;
    # imX, imY and a, b are all 1-based (MATLAB), so the 0-based offset is (b − 1, a − 1).
    table = read_xyz_table(need(WRGBD / "ceteke_pointnet" / "apple_1_1_1.pcd"), columns=6)
    crop = read_rgbd_crop(need(APPLE))
    assert table.shape == (3161, 6)
    assert crop.loc is not None
    row_off, col_off = crop.loc
    height, width = crop.depth.shape
    cols = table[:, 4].astype(int) - 1 - col_off
    rows = table[:, 5].astype(int) - 1 - row_off
    assert cols.min() >= 0
    assert rows.min() >= 0
    assert cols.max() < width
    assert rows.max() < height
    assert crop.mask is not None
    assert crop.mask[rows, cols].all()
    # Read the authors' way (row = imY − a, column = imX − b), no point lands in the crop.
    alt_rows = table[:, 5].astype(int) - 1 - col_off
    alt_cols = table[:, 4].astype(int) - 1 - row_off
    inside = (alt_rows >= 0) & (alt_rows < height) & (alt_cols >= 0) & (alt_cols < width)
    assert not inside.any()


def test_bad_rgbd_inputs_are_refused(tmp_path: Path) -> None:
    rgb = png_bytes(np.zeros((9, 10, 3), np.uint8))
    depth = png_bytes(np.full((9, 10), 700, np.uint16))
    assert read_rgbd_arrays(rgb, depth).depth.dtype == np.uint16
    other = png_bytes(np.full((8, 10), 700, np.uint16))
    with pytest.raises(MalformedFileError, match=r"is 10 × 9 .* is 10 × 8"):
        read_rgbd_arrays(rgb, other)
    with pytest.raises(MalformedFileError, match=r"depth image \(bytes\): not a PNG"):
        read_rgbd_arrays(rgb, b"not a png at all, just some bytes")
    with pytest.raises(MalformedFileError, match=r"rgb image \(bytes\): undecodable PNG"):
        read_rgbd_arrays(rgb[: len(rgb) // 2], depth)
    eight_bit = png_bytes(np.full((9, 10), 70, np.uint8))
    with pytest.raises(MalformedFileError, match="16-bit greyscale"):
        read_rgbd_arrays(rgb, eight_bit)
    with pytest.raises(MalformedFileError, match="colour image must be 8-bit"):
        read_rgbd_arrays(depth, depth)
    with pytest.raises(MalformedFileError, match="90 pixels exceeds max_pixels = 50"):
        read_rgbd_arrays(rgb, depth, max_pixels=50)
    # A 60-byte file claiming 10⁵ × 10⁵ pixels is refused on its header, before Pillow sees it.
    with pytest.raises(MalformedFileError, match="exceeds max_pixels = 4000000"):
        read_rgbd_arrays(png_header_only(100_000, 100_000), depth)
    with pytest.raises(MalformedFileError, match=r"mask image \(bytes\) is 10 × 8"):
        read_rgbd_arrays(rgb, depth, png_bytes(np.ones((8, 10), bool)))
    with pytest.raises(InvalidParameterError):
        read_rgbd_arrays(rgb, depth, max_pixels=0)

    # The same checks name both files when reading from disk.
    (tmp_path / "x_crop.png").write_bytes(rgb)
    (tmp_path / "x_depthcrop.png").write_bytes(other)
    with pytest.raises(
        MalformedFileError, match=r"x_crop\.png is 10 × 9.*x_depthcrop\.png is 10 × 8"
    ):
        read_rgbd_crop(tmp_path / "x_crop.png")
    (tmp_path / "x_depthcrop.png").unlink()
    with pytest.raises(MalformedFileError, match=r"x_depthcrop\.png: no such file"):
        read_rgbd_crop(tmp_path / "x_crop.png")


def test_palette_and_alpha_rgb_are_converted() -> None:
    rgba = np.zeros((4, 5, 4), np.uint8)
    rgba[..., 0] = 200
    rgba[..., 3] = 255
    depth = png_bytes(np.ones((4, 5), np.uint16))
    crop = read_rgbd_arrays(png_bytes(rgba), depth)
    assert crop.rgb.shape == (4, 5, 3)
    assert crop.rgb[0, 0].tolist() == [200, 0, 0]
    buf = io.BytesIO()
    Image.fromarray(rgba[..., :3]).convert("P", palette=Image.Palette.ADAPTIVE).save(
        buf, format="PNG"
    )
    np.testing.assert_array_equal(read_rgbd_arrays(buf.getvalue(), depth).rgb, crop.rgb)


def test_iter_rgbd_dataset_walks_classes_in_sorted_order(tmp_path: Path) -> None:
    rgb = png_bytes(np.zeros((3, 4, 3), np.uint8))
    depth = png_bytes(np.ones((3, 4), np.uint16))
    for cls, inst, name in [
        ("bowl", "bowl_2", "bowl_2_1_1"),
        ("apple", "apple_1", "apple_1_1_2"),
        ("apple", "apple_1", "apple_1_1_1"),
        ("apple", "apple_3", "apple_3_1_1"),
    ]:
        folder = tmp_path / cls / inst
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}_crop.png").write_bytes(rgb)
        (folder / f"{name}_depthcrop.png").write_bytes(depth)
    (tmp_path / "apple" / "apple_1" / "apple_1_1_1_loc.txt").write_text("5,7\n")
    (tmp_path / "README.txt").write_text("not a class folder")
    stream = iter_rgbd_dataset(tmp_path)
    first = next(stream)
    assert (first.label, Path(first.source).name, first.loc) == (
        "apple",
        "apple_1_1_1_crop.png",
        (6, 4),
    )
    rest = list(stream)
    assert [Path(c.source).name for c in rest] == [
        "apple_1_1_2_crop.png",
        "apple_3_1_1_crop.png",
        "bowl_2_1_1_crop.png",
    ]
    assert [c.label for c in rest] == ["apple", "apple", "bowl"]
    assert all(c.mask is None and c.loc is None for c in rest)
    with pytest.raises(MalformedFileError, match="no such folder"):
        iter_rgbd_dataset(tmp_path / "nothing")


def test_the_package_exports_every_format_module_s_readers() -> None:
    import importlib

    import oscl_core.readers as readers

    modules = ("velodyne", "tracklets", "crops", "kitti_object", "rgbd")
    names = [n for m in modules for n in importlib.import_module(f"oscl_core.readers.{m}").__all__]
    assert sorted(names) == sorted(readers.__all__)
    assert len(set(names)) == len(names)  # each reader lives in one module
    for name in names:
        assert getattr(readers, name).__module__.startswith("oscl_core.readers."), name
