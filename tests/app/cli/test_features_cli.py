"""``oscl learn-dictionaries`` and ``oscl features`` on small folders, as a user runs them."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from app.cli import main
from oscl_core.features.dictionaries import synthetic_scenes
from oscl_core.features.hmp import HMPDictionaries
from tests.conftest import SHARED

KITTI = SHARED / "data" / "kitti_raw_2011_09_26_drive_0001"


@pytest.fixture
def kitti_folder(tmp_path: Path) -> Path:
    """The first 10 crops of drive 0001 with ≥ 50 points, in a folder of the same layout."""
    if not (KITTI / "derived_object_crops" / "index.csv").exists():
        pytest.skip(f"{KITTI} is not present (shared/data is not beside the repo)")
    rows = list(
        csv.DictReader((KITTI / "derived_object_crops" / "index.csv").read_text().splitlines())
    )
    keep = [r for r in rows if int(r["n_points"]) >= 50][:10]
    out = tmp_path / "drive"
    (out / "derived_object_crops").mkdir(parents=True)
    for r in keep:
        shutil.copy(KITTI / r["file"], out / r["file"])
    with (out / "derived_object_crops" / "index.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(keep)
    return out


@pytest.fixture
def rgbd_folder(tmp_path: Path) -> Path:
    """A Washington-style tree of synthetic crops: 2 classes × 2 instances × 2 views."""
    root = tmp_path / "rgbd"
    scenes = iter(synthetic_scenes(8, size=56, seed=5))
    for cls in ("mug", "bowl"):
        for inst in (1, 2):
            folder = root / cls / f"{cls}_{inst}"
            folder.mkdir(parents=True)
            for view in (1, 2):
                rgb, depth = next(scenes)
                base = folder / f"{cls}_{inst}_1_{view}"
                Image.fromarray(rgb).save(f"{base}_crop.png")
                Image.fromarray(depth.astype(np.uint16)).save(f"{base}_depthcrop.png")
                (Path(f"{base}_loc.txt")).write_text("300,200\n")
    return root


def test_lidar_dictionaries_features_and_experiment(tmp_path: Path, kitti_folder: Path) -> None:
    dicts = tmp_path / "lidar_dict.npz"
    assert (
        main(
            [
                "learn-dictionaries",
                "--data",
                str(kitti_folder),
                "--out",
                str(dicts),
                "--atoms",
                "6",
                "12",
                "--iterations",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    d = HMPDictionaries.load(dicts)
    assert set(d.channels) == {"depth", "normal"}
    assert d["normal"].second.shape == (16 * 12, 24)
    one, two = tmp_path / "f1.npz", tmp_path / "f2.npz"
    for out, workers in ((one, "1"), (two, "2")):
        assert (
            main(
                [
                    "features",
                    "--data",
                    str(kitti_folder),
                    "--out",
                    str(out),
                    "--dictionaries",
                    str(dicts),
                    "--workers",
                    workers,
                    "--quiet",
                ]
            )
            == 0
        )
    with np.load(one) as a, np.load(two) as b:
        assert a["X"].shape == (10, 14 * (12 + 24))
        np.testing.assert_array_equal(a["X"], b["X"])  # processes change nothing
        np.testing.assert_allclose(np.linalg.norm(a["X"], axis=1), 1.0, atol=1e-5)
        assert a["y"].tolist()[:1] == ["Car"] and str(a["kind"]) == "lidar"  # noqa: PT018
    assert (
        main(
            [
                "experiment",
                "--data",
                str(one),
                "--out",
                str(tmp_path / "run"),
                "--omega",
                "2",
                "--no-plots",
                "--quiet",
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["n"] == 10


def test_rgbd_tree_features(tmp_path: Path, rgbd_folder: Path) -> None:
    dicts = tmp_path / "rgbd_dict.npz"
    assert (
        main(
            [
                "learn-dictionaries",
                "--data",
                str(rgbd_folder),
                "--out",
                str(dicts),
                "--atoms",
                "6",
                "10",
                "--iterations",
                "2",
                "--quiet",
            ]
        )
        == 0
    )
    out = tmp_path / "rgbd.npz"
    assert (
        main(
            [
                "features",
                "--data",
                str(rgbd_folder),
                "--out",
                str(out),
                "--dictionaries",
                str(dicts),
                "--workers",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    with np.load(out) as z:
        assert z["X"].shape == (8, 14 * (10 + 20 + 10 + 20))
        assert sorted(set(z["y"].tolist())) == ["bowl", "mug"]


@pytest.mark.slow  # paper-sized dictionaries
def test_without_dictionaries_the_shipped_default_set_is_used(
    tmp_path: Path, kitti_folder: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.services.dictionaries import SHIPPED

    monkeypatch.delenv("OSCL_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    default, shipped = tmp_path / "default.npz", tmp_path / "shipped.npz"
    for out, extra in ((default, []), (shipped, ["--dictionaries", str(SHIPPED)])):
        argv = ["features", "--data", str(kitti_folder), "--out", str(out)]
        assert main([*argv, "--workers", "1", "--quiet", *extra]) == 0
    assert not (tmp_path / "cache").exists(), "nothing learned, nothing cached"
    with np.load(default) as a, np.load(shipped) as b:
        assert a["X"].shape == (10, 21_000)
        np.testing.assert_array_equal(a["X"], b["X"])


def test_experiment_and_similarity_take_a_dataset_folder(
    tmp_path: Path, kitti_folder: Path
) -> None:
    dicts = tmp_path / "d.npz"
    main(
        [
            "learn-dictionaries",
            "--data",
            str(kitti_folder),
            "--out",
            str(dicts),
            "--atoms",
            "6",
            "12",
            "--iterations",
            "1",
            "--quiet",
        ]
    )
    out = tmp_path / "run"
    assert (
        main(
            [
                "experiment",
                "--data",
                str(kitti_folder),
                "--dictionaries",
                str(dicts),
                "--out",
                str(out),
                "--omega",
                "2",
                "--no-plots",
                "--quiet",
            ]
        )
        == 0
    )
    assert (out / "features.npz").exists()
    assert json.loads((out / "summary.json").read_text())["n"] == 10
    sim = tmp_path / "sim"
    assert (
        main(
            [
                "similarity",
                "--data",
                str(kitti_folder),
                "--dictionaries",
                str(dicts),
                "--out",
                str(sim),
                "--quiet",
            ]
        )
        == 0
    )
    assert set(json.loads((sim / "summary.json").read_text())["kernels"]) == {
        "icb",
        "gaussian",
        "cosine",
    }


def test_unknown_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["features", "--data", str(tmp_path), "--out", str(tmp_path / "x.npz")]) == 2
    assert "neither a KITTI crop folder" in capsys.readouterr().err


def test_learn_dictionaries_makes_the_default_set_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--default-set --compact`` is how app/data/hmp-default.npz was made (a small stand-in
    for the minutes-long learning here; its settings are default_dictionaries' own)."""
    import oscl_core.features.dictionaries as core

    seeds: list[int] = []

    def small(seed: int = 0, progress: object = None) -> HMPDictionaries:
        seeds.append(seed)
        return core.learn_hmp_dictionaries(
            {"depth": [d.astype(float) for _, d in synthetic_scenes(4, size=40)]},
            {"depth": (6, 10)},
            config=None,
            n_iter=1,
            seed=seed,
        )

    monkeypatch.setattr(core, "default_dictionaries", small)
    out = tmp_path / "d.npz"
    argv = ["learn-dictionaries", "--default-set", "--compact", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    assert seeds == [0]
    assert f"the default set (synthetic scenes, seed 0) → {out}" in capsys.readouterr().out
    with np.load(out) as z:
        assert z["depth_second"].dtype == np.int8
        assert z["depth_second_scale"].shape == (10,)
    assert main([*argv, "--data", str(tmp_path)]) == 2
    assert "--default-set takes neither --data nor --atoms" in capsys.readouterr().err
    assert main(["learn-dictionaries", "--out", str(out)]) == 2
    assert "give --data FOLDER (or --default-set)" in capsys.readouterr().err


def test_a_folder_of_loose_crops_is_read_and_what_it_skips_is_said(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Crops three folders down (the shared sample's layout), labelled by their names."""
    folder = tmp_path / "samples" / "a" / "b" / "c"
    folder.mkdir(parents=True)
    scenes = synthetic_scenes(3, size=40, seed=5)
    names = ("mug_1_1_1", "mug_1_1_2", "cell_phone_1_1_6")
    for (rgb, depth), base in zip(scenes, names, strict=True):
        Image.fromarray(rgb).save(folder / f"{base}_crop.png")
        if not base.startswith("cell"):  # RGB only, as in ../shared/data/wrgbd_samples
            Image.fromarray(depth.astype(np.uint16)).save(folder / f"{base}_depthcrop.png")
    dicts, out = tmp_path / "d.npz", tmp_path / "f.npz"
    root = str(tmp_path / "samples")
    learn = ["learn-dictionaries", "--data", root, "--out", str(dicts), "--atoms", "6", "12"]
    assert main([*learn, "--iterations", "1", "--quiet"]) == 0
    features = ["features", "--data", root, "--out", str(out), "--dictionaries", str(dicts)]
    assert main([*features, "--workers", "1", "--quiet"]) == 0
    err = capsys.readouterr().err
    phone = folder / "cell_phone_1_1_6_crop.png"
    skipped = f"oscl: skipped {phone}: no cell_phone_1_1_6_depthcrop.png beside it"
    assert err.count(skipped) == 2, err
    with np.load(out) as z:
        assert z["y"].tolist() == ["mug", "mug"]
