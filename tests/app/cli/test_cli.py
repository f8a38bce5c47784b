"""The ``oscl experiment`` and ``oscl similarity`` commands, run as a user would."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from oscl_core.evaluation.synthetic import make_stream
from tests.conftest import SHARED, conformance_stream

SUMMARY_KEYS = {
    "method",
    "n",
    "n_classes",
    "queries",
    "clusters",
    "accuracy",
    "homogeneity",
    "completeness",
    "v_measure",
    "insert_ms_mean",
    "insert_ms_p50",
    "insert_ms_p99",
    "insert_ms_max",
    "total_s",
}


@pytest.fixture
def stream_npz(tmp_path: Path) -> Path:
    X, y = make_stream(600, 32, n_classes=4, seed=1)
    path = tmp_path / "stream.npz"
    np.savez(path, X=X, y=np.array([f"class{k}" for k in y]))
    return path


@pytest.mark.parametrize("method", ["active", "exemplar", "osc", "osc-lp"])
def test_experiment_writes_every_output(tmp_path: Path, stream_npz: Path, method: str) -> None:
    out = tmp_path / method
    assert (
        main(
            [
                "experiment",
                "--data",
                str(stream_npz),
                "--method",
                method,
                "--out",
                str(out),
                "--theta",
                "0.8",
                "--omega",
                "5",
                "--quiet",
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary.keys() >= SUMMARY_KEYS
    assert summary["method"] == method
    assert summary["n"] == 600
    assert summary["n_classes"] == 4
    assert 0.0 <= summary["accuracy"] <= 1.0
    if method == "active":  # asks within its budget (10 %), not once per center
        assert 0 < summary["queries"] <= 0.15 * 600
        assert summary["clusters"] > 0
    else:
        assert summary["queries"] >= summary["clusters"] > 0
    rows = list(csv.DictReader((out / "assignments.csv").read_text().splitlines()))
    assert len(rows) == 600
    assert {"index", "role", "center", "label", "queried"} <= rows[0].keys()
    assert sum(int(r["queried"]) for r in rows) == summary["queries"]
    centers = {int(r["center"]) for r in rows}
    assert all(rows[c]["role"] == "center" for c in centers)
    curves = list(csv.DictReader((out / "curves.csv").read_text().splitlines()))
    assert [int(c["n"]) for c in curves] == list(range(50, 601, 50))
    for png in ("fig5_quality.png", "fig6_queries.png", "fig7_insertion_time.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_seed_same_results(tmp_path: Path, stream_npz: Path) -> None:
    def run(name: str, seed: int) -> tuple[dict, str]:
        out = tmp_path / name
        main(
            [
                "experiment",
                "--data",
                str(stream_npz),
                "--out",
                str(out),
                "--shuffle",
                "--seed",
                str(seed),
                "--omega",
                "5",
                "--no-plots",
                "--quiet",
            ]
        )
        s = json.loads((out / "summary.json").read_text())
        return {k: v for k, v in s.items() if "ms" not in k and k != "total_s"}, (
            out / "assignments.csv"
        ).read_text()

    a, b, c = run("a", 7), run("b", 7), run("c", 8)
    assert a == b
    assert a[1] != c[1]  # another shuffle, another stream order


@pytest.mark.slow  # ~30 s; tests/core/cluster/test_conformance.py checks the same partitions
def test_experiment_reproduces_the_cpp_partition_from_the_command_line(tmp_path: Path) -> None:
    z = conformance_stream("stream_d100")
    out = tmp_path / "conf"
    assert (
        main(
            [
                "experiment",
                "--data",
                str(SHARED / "conformance/stream_d100.npz"),
                "--method",
                "exemplar",
                "--out",
                str(out),
                "--dtype",
                "float64",
                "--xi",
                "0",
                "--no-plots",
                "--quiet",
            ]
        )
        == 0
    )
    rows = list(csv.DictReader((out / "assignments.csv").read_text().splitlines()))
    assert [int(r["center"]) for r in rows] == z["nn_center_5000"].tolist()
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["clusters"], summary["queries"]) == (186, 362)


def test_answer_delay_keeps_labels_pending_for_a_while(tmp_path: Path, stream_npz: Path) -> None:
    out = tmp_path / "late"
    main(
        [
            "experiment",
            "--data",
            str(stream_npz),
            "--method",
            "exemplar",
            "--out",
            str(out),
            "--omega",
            "5",
            "--answer-delay",
            "100",
            "--no-plots",
            "--quiet",
        ]
    )
    now = json.loads((tmp_path.joinpath("late") / "summary.json").read_text())
    main(
        [
            "experiment",
            "--data",
            str(stream_npz),
            "--method",
            "exemplar",
            "--out",
            str(tmp_path / "now"),
            "--omega",
            "5",
            "--no-plots",
            "--quiet",
        ]
    )
    at_once = json.loads((tmp_path / "now" / "summary.json").read_text())
    assert now["prequential_accuracy"] < at_once["prequential_accuracy"]
    assert now["accuracy"] == at_once["accuracy"]  # the graph does not depend on answers


def test_similarity_analysis_writes_table_and_plot(
    tmp_path: Path, stream_npz: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sim"
    assert (
        main(["similarity", "--data", str(stream_npz), "--out", str(out), "--sample", "200"]) == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["kernels"]) == {"icb", "gaussian", "cosine"}
    for k in summary["kernels"].values():  # well-separated synthetic classes
        assert k["fraction_self_best"] == 1.0
    rows = list(csv.DictReader((out / "similarity_table.csv").read_text().splitlines()))
    assert len(rows) == 3 * 4
    assert (out / "fig4.png").read_bytes()[:4] == b"\x89PNG"
    assert "icb" in capsys.readouterr().out


def test_bad_data_gives_a_clear_error_and_exit_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(bad, X=np.zeros((3, 2)))
    assert main(["experiment", "--data", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "must hold arrays X and y" in capsys.readouterr().err
    assert main(["experiment", "--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "neither a KITTI crop folder" in capsys.readouterr().err
    nan = tmp_path / "nan.npz"
    np.savez(nan, X=np.full((3, 2), np.nan), y=np.zeros(3))
    assert main(["experiment", "--data", str(nan), "--out", str(tmp_path / "o")]) == 2
    assert "NaN" in capsys.readouterr().err


def test_the_console_script_is_installed() -> None:
    script = Path(sys.executable).with_name("oscl")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "app.cli"]
    done = subprocess.run([*cmd, "--help"], capture_output=True, text=True, check=True)
    assert "experiment" in done.stdout
    assert "similarity" in done.stdout


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out == f"oscl {version('oscl')}\n"


@pytest.mark.parametrize(
    ("argv", "usage"),
    [
        (["serve", "--prot", "9000"], "usage: oscl serve "),
        (["users", "add", "bob", "--prot"], "usage: oscl users add "),
        (["push", "data.npz", "--url", "http://x", "--bacth", "3"], "usage: oscl push "),
    ],
)
def test_an_unknown_option_is_reported_with_its_commands_usage(
    argv: list[str], usage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(usage), err
    command = usage.removeprefix("usage: ").strip()  # "oscl serve", "oscl users add"
    first = next(i for i, a in enumerate(argv) if a in ("--prot", "--bacth"))
    unknown = " ".join(argv[first:])
    assert err.rstrip().endswith(f"{command}: error: unrecognized arguments: {unknown}")
