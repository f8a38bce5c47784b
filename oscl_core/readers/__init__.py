"""Readers of the raw data formats: KITTI scans, boxes and labels, Washington RGB-D crops.

One module per format (``velodyne``, ``tracklets``, ``crops``, ``kitti_object``,
``rgbd``, sharing ``_base``); this package re-exports every reader.

Every reader takes a path (``str`` or :class:`pathlib.Path`) and raises
:class:`~oscl_core.exceptions.MalformedFileError` naming the file and the problem
when the file is missing, truncated or malformed; nothing is repaired silently.

KITTI Velodyne
    :func:`read_velodyne_bin` (``.bin``, float32 x, y, z, intensity),
    :func:`read_pcd` (ASCII PCD v0.7), :func:`read_xyz_table` (a header-less table).
KITTI raw tracklets
    :func:`read_tracklets` parses ``tracklet_labels.xml`` into :class:`Tracklet`
    records; :func:`points_in_tracklet_box` and :func:`crop_frame` cut the objects
    out of a scan; :func:`iter_kitti_crops` streams crops already cut and saved.
KITTI object benchmark
    :func:`read_label_2` (:class:`ObjectLabel`), :func:`read_calib` (:class:`Calib`)
    and :func:`points_in_camera_box`.
Washington RGB-D Object dataset
    :func:`read_rgbd_crop` (a ``*_crop.png`` and its siblings),
    :func:`read_rgbd_arrays` (the same from in-memory PNG bytes, for uploads) and
    :func:`iter_rgbd_dataset` (a ``<class>/<instance>/*_crop.png`` tree).

Two box conventions are in use. A tracklet box lives in Velodyne coordinates
(x forward, y left, z up); its pose (tx, ty, tz) is the centre of the box's
*bottom* face and rz its yaw, so a point is inside when, translated by −t and
rotated by −rz, it satisfies ``|x| ≤ l/2, |y| ≤ w/2, 0 ≤ z ≤ h``. A ``label_2``
box lives in rectified camera coordinates (x right, y down, z forward); (x, y, z)
is again the bottom-face centre and ry the yaw about the camera's y axis, so the
box spans ``y − h ≤ Y ≤ y`` and a point is inside when, in the box frame,
``|x′| ≤ l/2, |z′| ≤ w/2, −h ≤ y′ ≤ 0``. Both tests are inclusive.

Example
-------
A box 4 m long, 2 m wide and 1.5 m high, yawed by 90°: its length now runs along y.

>>> import numpy as np
>>> pts = np.array([[10.0, 1.5, 0.5], [11.5, 0.0, 0.5], [10.0, 0.0, 1.6]], dtype=np.float32)
>>> points_in_tracklet_box(pts, tx=10.0, ty=0.0, tz=0.0, rz=np.pi / 2, h=1.5, w=2.0, l=4.0)
array([ True, False, False])
"""

from __future__ import annotations

from .crops import LidarCrop, iter_kitti_crops, read_kitti_crop_index
from .kitti_object import Calib, ObjectLabel, points_in_camera_box, read_calib, read_label_2
from .rgbd import RgbdCrop, iter_rgbd_dataset, read_rgbd_arrays, read_rgbd_crop
from .tracklets import Tracklet, crop_frame, points_in_tracklet_box, read_tracklets
from .velodyne import read_pcd, read_velodyne_bin, read_xyz_table

__all__ = [
    "Calib",
    "LidarCrop",
    "ObjectLabel",
    "RgbdCrop",
    "Tracklet",
    "crop_frame",
    "iter_kitti_crops",
    "iter_rgbd_dataset",
    "points_in_camera_box",
    "points_in_tracklet_box",
    "read_calib",
    "read_kitti_crop_index",
    "read_label_2",
    "read_pcd",
    "read_rgbd_arrays",
    "read_rgbd_crop",
    "read_tracklets",
    "read_velodyne_bin",
    "read_xyz_table",
]
