"""Replay of recordings: exact regression on the committed files, CLI, report."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from online_wiener import cli
from online_wiener.batch import equation_error
from online_wiener.mcap_io import (
    SAMPLE_SCHEMA,
    Recorder,
    encode,
    make_metadata,
    read_recording,
    sample_payload,
    write_simulation,
)
from online_wiener.numeric_platform import numeric_platform, same_platform
from online_wiener.recursive import OnlineIdentifier
from online_wiener.replay import first_difference, replay
from online_wiener.systems import generate, paper_system

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = ["paper_sigma0025.mcap", "parameter_change.mcap"]


def run_cli(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return rc, out, err


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """A 1200-sample paper recording with estimates every 10 samples."""
    path = tmp_path_factory.mktemp("rec") / "small.mcap"
    write_simulation(path, generate(paper_system(), 1200, 0.025, seed=4), with_estimates=True, seed=4,
                     system="paper")
    return path


# ------------------------------------------------------- committed files
@pytest.mark.parametrize("name", RECORDINGS)
def test_committed_recording_replays(name, capsys):
    """Byte for byte on the platform that made it, within the tolerance elsewhere (test_platform.py)."""
    path = ROOT / "recordings" / name
    assert path.stat().st_size < 2_000_000
    rec = read_recording(path)
    assert not rec.truncated and rec.metadata["source"] == "simulate"
    d = rec.plant("paper")
    assert d.n == 20000 and len(d.estimates) == 1000
    rc, out, err = run_cli(["replay", path, "--compare"], capsys)
    assert rc == 0, err
    same = same_platform(rec.meta_json("platform"), numeric_platform())
    how = "all equal" if same else "all within the tolerance"
    assert f"compared 1000 recorded estimates: {how}" in out


def test_committed_parameter_change_recording_has_its_configuration():
    rec = read_recording(ROOT / "recordings" / "parameter_change.mcap")
    assert rec.options["forgetting"] == 0.999 and rec.orders == (2, 2, 5)
    truth = rec.meta_json("truth")
    assert [t["seq"] for t in truth] == [0, 10000]
    assert truth[0]["model"]["a"] != truth[1]["model"]["a"] and truth[0]["model"]["b"] == truth[1]["model"]["b"]


def test_a_different_option_fails_at_the_first_estimate_naming_seq_and_field(capsys):
    path = ROOT / "recordings" / "paper_sigma0025.mcap"
    rec = read_recording(path)
    first = rec.plant().estimates[0]
    # byte for byte (the recording's platform, or asked for): one line naming the estimate and field
    rc, out, err = run_cli(["replay", path, "--compare", "--exact", "--option", "p0=1000.0"], capsys)
    assert rc == 1
    assert f"seq {first['seq']}: field '" in err and "differs: recorded" in err
    assert len(err.strip().splitlines()) == 1
    # the default rule on any platform: the same estimate, after the line naming the tolerance
    # when the recording was made on another platform
    rc, out, err = run_cli(["replay", path, "--compare", "--option", "p0=1000.0"], capsys)
    lines = err.strip().splitlines()
    here = same_platform(rec.meta_json("platform"), numeric_platform())
    assert rc == 1 and len(lines) == (1 if here else 2)
    assert f"seq {first['seq']}: field '" in lines[-1] and "differs" in lines[-1]


# ---------------------------------------------------------- compare logic
def test_tampered_estimate_is_reported_with_its_seq_and_field(small, tmp_path, capsys):
    rec = read_recording(small)
    d = rec.plant()
    target = d.estimates[57]
    tampered = tmp_path / "tampered.mcap"
    with Recorder(tampered, metadata={k: v for k, v in rec.metadata.items() if k not in ("version", "prefix")}) as w:
        ests = {m["seq"]: m for m in d.estimates}
        for s, t, u, y in zip(d.seq.tolist(), d.t.tolist(), d.u.tolist(), d.y.tolist()):
            w.write_sample("paper", "u", s, t, u, log_time=t)
            w.write_sample("paper", "y", s, t, y, log_time=t)
            if s in ests:
                m = dict(ests[s])
                if s == target["seq"]:
                    m["b"] = [m["b"][0], np.nextafter(m["b"][1], 1.0)]  # one ulp
                w.write_estimate("paper", m, s, t, log_time=t)
    res = replay(tampered, compare=True)
    assert not res.ok and res.mismatch.seq == target["seq"] and res.mismatch.field == "b[1]"
    assert res.compared == 58
    rc, out, err = run_cli(["replay", tampered, "--compare"], capsys)
    assert rc == 1 and f"seq {target['seq']}: field 'b[1]' differs" in err
    assert replay(small, compare=True).ok


def test_first_difference_is_exact():
    assert first_difference({"a": [0.0]}, {"a": [-0.0]}) == ("a[0]", 0.0, -0.0)
    assert first_difference({"a": [1.0]}, {"a": [1.0, 2.0]})[0] == "a[1]"
    assert first_difference({"n": 1, "x": 2}, {"n": 1})[0] == "x"


def test_recorded_estimate_without_replayed_sample_is_a_mismatch(small, tmp_path):
    rec = read_recording(small)
    d = rec.plant()
    p = tmp_path / "extra.mcap"
    with Recorder(p, metadata={"orders": [2, 2, 5], "options": rec.options}) as w:
        for s, t, u, y in zip(d.seq.tolist()[:100], d.t.tolist(), d.u.tolist(), d.y.tolist()):
            w.write_sample("paper", "u", s, t, u)
            w.write_sample("paper", "y", s, t, y)
        for m in d.estimates[:10]:
            w.write_estimate("paper", m, m["seq"], m["t"])
        w.write_estimate("paper", d.estimates[20], 500, 500)  # no sample 500 in this file
    res = replay(p, compare=True)
    assert res.mismatch is not None and res.mismatch.seq == 500 and res.compared == 10
    assert "no replayed counterpart" in str(res.mismatch)


# -------------------------------------------------------------- semantics
def test_replay_equals_the_identifier_on_the_same_samples(small, capsys):
    d = generate(paper_system(), 1200, 0.025, seed=4)
    ident = OnlineIdentifier(2, 2, 5)
    want = ident.update_many(d.u, d.y).to_dict()
    rc, out, err = run_cli(["replay", small, "--json"], capsys)
    assert rc == 0
    assert json.loads(out) == {**want, "online": True}
    # the estimate at seq i includes samples 0..i
    ident = OnlineIdentifier(2, 2, 5)
    est = ident.update_many(d.u[:500], d.y[:500])
    m = next(m for m in read_recording(small).plant().estimates if m["seq"] == 499)
    assert encode(m) == encode({**est.to_dict(), "seq": 499, "t": 499_000_000})


def test_output_recording_replays_and_compares(small, tmp_path, capsys):
    out_path = tmp_path / "est.mcap"
    rc, out, err = run_cli(["replay", small, "--output", out_path, "--every", 7], capsys)
    assert rc == 0 and f"to {out_path}" in out
    rec = read_recording(out_path)
    d = rec.plant()
    src = read_recording(small).plant()
    assert d.u.tolist() == src.u.tolist() and d.y.tolist() == src.y.tolist()
    assert [m["seq"] for m in d.estimates] == list(range(6, 1200, 7)) + [1199]
    assert rec.metadata["source"] == "replay" and rec.meta_json("every") == 7
    assert rec.meta_json("truth") == read_recording(small).meta_json("truth")
    rc, out, err = run_cli(["replay", out_path, "--compare"], capsys)
    assert rc == 0 and "all equal" in out


def test_gaps_restart_the_lag_buffers(tmp_path):
    d = generate(paper_system(), 900, 0.025, seed=6)
    p = tmp_path / "gap.mcap"
    keep = [i for i in range(900) if not 400 <= i < 410]
    with Recorder(p, metadata=make_metadata((2, 2, 5), {})) as w:
        for i in keep:
            w.write_sample("paper", "u", i, i, d.u[i])
            w.write_sample("paper", "y", i, i, d.y[i])
    res = replay(p)
    ident = OnlineIdentifier(2, 2, 5)
    ident.update_many(d.u[:400], d.y[:400])
    ident.restart_lags()
    want = ident.update_many(d.u[410:], d.y[410:])
    assert res.final.to_dict() == want.to_dict()
    assert res.recording.plant().counts["gaps"] == 1
    no_restart = OnlineIdentifier(2, 2, 5).update_many(d.u[keep], d.y[keep])
    assert no_restart.to_dict() != want.to_dict()  # the restart matters


def test_time_range(small, capsys):
    rc, out, err = run_cli(["replay", small, "--start", 0.5, "--end", 1.0, "--json"], capsys)
    assert rc == 0 and json.loads(out)["n"] == 500


def test_foreign_recording_needs_orders(tmp_path, capsys):
    d = generate(paper_system(), 600, 0.025, seed=8)
    p = tmp_path / "foreign.mcap"
    schema = json.dumps(SAMPLE_SCHEMA).encode()
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(library="another-tool")
        sid = w.register_schema("online_wiener.Sample", "jsonschema", schema)
        cu = w.register_channel("lab/rig1/u", "json", sid)
        cy = w.register_channel("lab/rig1/y", "json", sid)
        for i in range(600):
            w.add_message(cu, log_time=i, data=sample_payload(i, i * 1000, d.u[i]), publish_time=i * 1000)
            w.add_message(cy, log_time=i, data=sample_payload(i, i * 1000, d.y[i]), publish_time=i * 1000)
        w.finish()
    rc, out, err = run_cli(["replay", p], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--orders" in err
    rc, out, err = run_cli(["replay", p, "--orders", 2, 2, 5, "--json"], capsys)
    assert rc == 0
    assert json.loads(out) == {**OnlineIdentifier(2, 2, 5).update_many(d.u, d.y).to_dict(), "online": True}
    rc, out, err = run_cli(["replay", p, "--orders", 2, 2, 5, "--compare"], capsys)
    assert rc == 2 and "no estimates" in err


def test_bad_replay_arguments(small, capsys):
    for argv in (["--rate", 2.0], ["--connect", "tcp/127.0.0.1:1"], ["--rate", -1, "--connect", "tcp/127.0.0.1:1"],
                 ["--orders", 0, 2, 5], ["--every", 0], ["--option", "nonsense=1"], ["--option", "novalue"],
                 ["--plant", "other"], ["--output", small]):
        rc, out, err = run_cli(["replay", small, *argv], capsys)
        assert rc == 2, argv
        assert len(err.strip().splitlines()) == 1, (argv, err)


def test_several_plants_need_plant(tmp_path, capsys):
    p = tmp_path / "two.mcap"
    d = generate(paper_system(), 300, 0.025, seed=9)
    with Recorder(p, metadata=make_metadata((2, 2, 5), {})) as w:
        for i in range(300):
            for plant in ("a", "b"):
                w.write_sample(plant, "u", i, i, d.u[i])
                w.write_sample(plant, "y", i, i, d.y[i] * (1 if plant == "a" else 1.0))
    rc, out, err = run_cli(["replay", p], capsys)
    assert rc == 2 and "--plant" in err
    rc, out, err = run_cli(["replay", p, "--plant", "b", "--json"], capsys)
    assert rc == 0 and json.loads(out)["n"] == 300


def test_no_progress_bar_when_stderr_is_not_a_terminal(small, capsys):
    rc, out, err = run_cli(["replay", small], capsys)
    assert rc == 0 and err == "" and "\r" not in out


def test_progress_bar_on_a_stream(small):
    import io

    buf = io.StringIO()
    replay(small, progress=buf)
    assert "\rreplay [" in buf.getvalue() and "1200/1200 samples" in buf.getvalue()


# ------------------------------------------------------------------ report
def test_report_writes_the_three_pngs(small, tmp_path, capsys):
    outdir = tmp_path / "report"
    rc, out, err = run_cli(["report", small, "--output", outdir], capsys)
    assert rc == 0, err
    files = out.split()
    assert [os.path.basename(f) for f in files] == ["parameters.png", "nonlinearity.png", "residuals.png"]
    for f in files:
        data = Path(f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    rc, out, err = run_cli(["report", tmp_path / "missing.mcap", "--output", outdir], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1


def test_report_uses_the_recorded_delay(tmp_path, capsys):
    """The residual and nonlinearity panels use the final estimate's model with its delay."""
    from online_wiener import report

    path = tmp_path / "d3.mcap"
    rc, out, err = run_cli(["simulate", "--delay", "3", "--samples", "3000", "--sigma", "0.01", "--seed", "2",
                            "--with-estimates", "--output", path], capsys)
    assert rc == 0, err
    est = read_recording(path).plant().estimates
    model = report._final_model(est)
    assert model.delay == 3
    e = equation_error(model, read_recording(path).plant().u, read_recording(path).plant().y)
    assert float(np.sqrt(np.mean(e ** 2))) < 0.05  # the delay-1 model's residuals are an order larger
    rc, out, err = run_cli(["report", path, "--output", tmp_path / "rep"], capsys)
    assert rc == 0, err
