"""The `simulate` and `identify` commands: round trip, bad CSV input, bad arguments."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from online_wiener import WienerModel
from online_wiener import batch as B
from online_wiener import cli
from online_wiener.data import read_csv
from online_wiener.systems import generate, paper_system


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, out: str, err: str) -> str:
    assert rc == 2, (rc, out, err)
    assert out == ""
    assert "Traceback" not in err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].strip(), err
    return lines[0]


@pytest.fixture(scope="module")
def sim_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "run.csv"
    rc = cli.main(["simulate", "--system", "paper", "--samples", "3000", "--sigma", "0.02", "--seed", "7",
                   "--output", str(path)])
    assert rc == 0
    return path


# ------------------------------------------------------------------ round trip
def test_simulate_writes_the_generated_data(sim_csv):
    u, y = read_csv(sim_csv)
    d = generate(paper_system(), 3000, 0.02, seed=7)
    assert sim_csv.read_text().splitlines()[0] == "u,y"
    np.testing.assert_array_equal(u, d.u)  # repr floats: exact
    np.testing.assert_array_equal(y, d.y)


@pytest.mark.parametrize(
    "argv, method, instruments",
    [
        (["--method", "ls"], "ls", None),
        (["--method", "iv"], "iv", None),
        (["--method", "oviv", "--iterations", "2"], "oviv", None),
        (["--method", "2siv", "--instruments", "paper"], "2siv", "paper"),
        (["--method", "2siv", "--instruments", "simulated"], "2siv", "simulated"),
        ([], "2siv", B.DEFAULT_STAGE2_INSTRUMENTS),
    ],
)
def test_identify_json_round_trip(capsys, sim_csv, argv, method, instruments):
    rc, out, err = run(capsys, "identify", sim_csv, "--orders", "2", "2", "5", "--json", *argv)
    assert rc == 0, err
    assert "NaN" not in out and "Infinity" not in out
    d = json.loads(out)
    assert d["method"] == method
    assert (d["na"], d["nb"], d["r"]) == (2, 2, 5)
    for key in ("theta", "sigma2", "cond", "aux_stable", "stability_actions", "iterations", "stable"):
        assert key in d
    model = WienerModel.from_dict(d)
    u, y = read_csv(sim_csv)
    opts = {}
    if method != "ls":
        opts["iterations"] = 2 if method == "oviv" else 3
    if instruments:
        opts["instruments"] = instruments
        assert d["instruments"] == instruments
    ref = B.identify(u, y, 2, 2, 5, method=method, **opts)
    assert model == ref.model  # bit-identical through CSV and JSON
    assert d["iterations"] == ref.iterations
    assert d["theta"] == ref.theta.tolist()
    e = B.equation_error(model, u, y)
    assert d["sigma2"] == pytest.approx(float(np.mean(e * e)), rel=1e-12)


def test_identify_text_output(capsys, sim_csv):
    rc, out, err = run(capsys, "identify", sim_csv, "--orders", "2", "2", "5", "--method", "oviv")
    assert rc == 0, err
    assert out.startswith("method oviv")
    assert "gamma =" in out and "samples 3000" in out


def test_identify_other_orders(capsys, sim_csv):
    rc, out, err = run(capsys, "identify", sim_csv, "--orders", "3", "1", "3", "--json", "--method", "ls")
    assert rc == 0, err
    d = json.loads(out)
    assert (d["na"], d["nb"], d["r"]) == (3, 1, 3)
    assert len(d["a"]) == 3 and len(d["b"]) == 1 and len(d["gamma"]) == 4


def test_subprocess_round_trip_and_error(tmp_path):
    """The real console entry point: exit codes, stdout JSON, a one-line stderr."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    csv = tmp_path / "s.csv"
    cmd = [sys.executable, "-m", "online_wiener.cli"]
    p = subprocess.run(cmd + ["simulate", "--samples", "800", "--sigma", "0.01", "--seed", "3", "--output", str(csv)],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    assert "800 samples" in p.stdout
    p = subprocess.run(cmd + ["identify", str(csv), "--orders", "2", "2", "5", "--json"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert WienerModel.from_dict(d).orders == (2, 2, 5)
    bad = tmp_path / "bad.csv"
    bad.write_text("u,y\n0.1,0.2\n0.3,nan\n")
    p = subprocess.run(cmd + ["identify", str(bad), "--orders", "2", "2", "5"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 2
    assert p.stdout == ""
    assert "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1 and "row 3" in p.stderr and "not finite" in p.stderr


# ------------------------------------------------------------------ bad CSV input
def _rows(n: int, start: int = 0) -> str:
    rng = np.random.default_rng(start)
    return "".join(f"{a!r},{b!r}\n" for a, b in rng.uniform(-1, 1, (n, 2)).tolist())


BAD_CSV = {
    # name: (content, row named, reason fragment)
    "missing-column-y": ("u,x\n" + _rows(30), "row 1", "missing column 'y'"),
    "missing-column-u": ("time,y\n" + _rows(30), "row 1", "missing column 'u'"),
    "non-numeric": ("u,y\n" + _rows(5) + "0.5,abc\n" + _rows(30), "row 7", "column y is not a number: 'abc'"),
    "non-numeric-u": ("u,y\n" + _rows(40) + "--1,0.5\n", "row 42", "column u is not a number"),
    "empty-field": ("u,y\n" + _rows(3) + ",0.5\n" + _rows(30), "row 5", "column u is not a number: ''"),
    "nan": ("u,y\n" + _rows(2) + "0.5,nan\n" + _rows(30), "row 4", "column y is not finite: 'nan'"),
    "inf": ("u,y\n" + _rows(20) + "inf,0.5\n" + _rows(30), "row 22", "column u is not finite: 'inf'"),
    "minus-inf": ("u,y\n" + _rows(20) + "0.1,-Infinity\n", "row 22", "column y is not finite"),
    "short-row": ("u,y\n" + _rows(8) + "0.5\n" + _rows(30), "row 10", "expected 2 fields, got 1"),
    "too-few-samples": ("u,y\n" + _rows(10), "row 12", "after 10 samples, at least 19 needed"),
    "one-short": ("u,y\n" + _rows(18), "row 20", "after 18 samples, at least 19 needed"),
    "empty-file": ("", "row 1", "empty file"),
    "header-only": ("u,y\n", "row 2", "no samples after the header"),
    "header-and-blank-lines": ("u,y\n\n\n", "row 4", "no samples after the header"),
}


@pytest.mark.parametrize("name", list(BAD_CSV))
def test_bad_csv_gives_exit_2_and_one_line(capsys, tmp_path, name):
    content, row, reason = BAD_CSV[name]
    path = tmp_path / f"{name}.csv"
    path.write_text(content)
    for method in ("2siv", "ls"):
        line = assert_one_line_error(*run(capsys, "identify", path, "--orders", "2", "2", "5", "--method", method))
        assert str(path) in line
        assert f"{row}:" in line, line
        assert reason in line, line


def test_unreadable_files(capsys, tmp_path):
    line = assert_one_line_error(*run(capsys, "identify", tmp_path / "nope.csv", "--orders", "2", "2", "5"))
    assert "nope.csv" in line and "cannot open" in line
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81garbage\n")
    line = assert_one_line_error(*run(capsys, "identify", binary, "--orders", "2", "2", "5"))
    assert "row 1" in line
    line = assert_one_line_error(*run(capsys, "identify", tmp_path, "--orders", "2", "2", "5"))
    assert str(tmp_path) in line


def test_enough_samples_is_accepted_and_bom_and_extra_columns(capsys, tmp_path):
    d = generate(paper_system(), 19, 0.01, seed=0)
    path = tmp_path / "ok.csv"
    path.write_text("\ufefft,u,y\n" + "".join(f"{i},{a!r},{b!r}\n" for i, (a, b) in enumerate(zip(d.u.tolist(), d.y.tolist()))))
    rc, out, err = run(capsys, "identify", path, "--orders", "2", "2", "5", "--method", "ls", "--json")
    assert rc == 0, err
    assert json.loads(out)["method"] == "ls"


def test_non_exciting_and_huge_data(capsys, tmp_path):
    flat = tmp_path / "flat.csv"
    flat.write_text("u,y\n" + "0,1\n" * 100)
    line = assert_one_line_error(*run(capsys, "identify", flat, "--orders", "2", "2", "5"))
    assert "singular" in line
    huge = tmp_path / "huge.csv"
    huge.write_text("u,y\n" + "".join(f"{a!r},{b * 1e80!r}\n" for a, b in np.random.default_rng(1).uniform(-1, 1, (100, 2)).tolist()))
    line = assert_one_line_error(*run(capsys, "identify", huge, "--orders", "2", "2", "5"))
    assert "overflow" in line


# ------------------------------------------------------------------ bad arguments
@pytest.mark.parametrize(
    "orders, fragment",
    [
        (["2", "2"], "--orders"),
        (["2"], "--orders"),
        (["a", "2", "5"], "invalid int value: 'a'"),
        (["2", "2.5", "5"], "invalid int value"),
        (["0", "2", "5"], "NA must be >= 1"),
        (["2", "-1", "5"], "NB must be >= 1"),
        (["2", "2", "0"], "R must be >= 1"),
        (["1000", "2", "5"], "at least 6007 needed"),
    ],
)
def test_bad_orders_give_exit_2(capsys, sim_csv, orders, fragment):
    line = assert_one_line_error(*run(capsys, "identify", sim_csv, "--orders", *orders))
    assert fragment in line, line


def test_missing_orders_and_bad_options(capsys, sim_csv):
    line = assert_one_line_error(*run(capsys, "identify", sim_csv))
    assert "--orders" in line
    line = assert_one_line_error(*run(capsys, "identify", sim_csv, "--orders", "2", "2", "5", "--method", "magic"))
    assert "magic" in line
    line = assert_one_line_error(*run(capsys, "identify", sim_csv, "--orders", "2", "2", "5", "--iterations", "0"))
    assert "iterations" in line
    line = assert_one_line_error(*run(capsys, "identify", sim_csv, "--orders", "2", "2", "5",
                                      "--instruments", "measured"))
    assert "measured" in line


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--samples", "0"], "--samples"),
        (["--sigma", "-0.1"], "--sigma"),
        (["--sigma", "nan"], "--sigma"),
        (["--system", "other"], "other"),
        (["--samples", "ten"], "invalid int value"),
    ],
)
def test_bad_simulate_arguments(capsys, tmp_path, args, fragment):
    out = tmp_path / "x.csv"
    line = assert_one_line_error(*run(capsys, "simulate", "--output", out, *args))
    assert fragment in line, line
    assert not out.exists()


def test_simulate_to_unwritable_path(capsys, tmp_path):
    line = assert_one_line_error(*run(capsys, "simulate", "--samples", "10", "--output", tmp_path / "no" / "x.csv"))
    assert "x.csv" in line
