"""Replay comparison across numeric platforms (online_wiener.numeric_platform, online_wiener.comparison).

A recording replays byte for byte on the numeric platform that wrote it, and within a tolerance on
each field's scale elsewhere.  Another platform is made here without touching the machine's BLAS
settings: the recorded estimates come from the same identifier fed with samples perturbed in their
last bit, which changes its arithmetic at the level of a kernel's rounding, and the metadata names
another platform, written with the official ``mcap`` writer.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from online_wiener import cli
from online_wiener.comparison import DEFAULT_RTOL, choose_rule, field_scale, tolerant_difference
from online_wiener.mcap_io import Recorder, encode, make_metadata, read_recording, write_simulation
from online_wiener.numeric_platform import describe, numeric_platform, same_platform
from online_wiener.replay import replay
from online_wiener.systems import generate, paper_system

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "recordings" / "paper_sigma0025.mcap"
OTHER = {**numeric_platform(), "blas": "openblas 0.3.21 Sandybridge", "simd": "baseline"}


def run_cli(args, capsys):
    rc = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def rewrite(src: Path, dst: Path, *, platform=None, edit=None) -> None:
    """Copy ``src`` with the official ``mcap`` writer, metadata ``platform`` replaced (dropped for
    ``None``) and every estimate message passed through ``edit(msg) -> msg``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        for md in reader.iter_metadata():
            data = {k: v for k, v in md.metadata.items() if k != "platform"}
            if platform is not None:
                data["platform"] = json.dumps(platform, sort_keys=True)
            w.add_metadata(md.name, data)
        channels: dict[int, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in channels:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                          dict(channel.metadata))
            data = msg.data
            if edit is not None and channel.topic.endswith("/estimate"):
                data = encode(edit(json.loads(data)))
            w.add_message(channels[channel.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()


@pytest.fixture(scope="module")
def other_platform(tmp_path_factory, ulp_perturbed_estimates) -> Path:
    """The paper recording as another platform would have written it (last-bit different estimates)."""
    dst = tmp_path_factory.mktemp("platform") / "other.mcap"
    est = ulp_perturbed_estimates(PAPER)
    rewrite(PAPER, dst, platform=OTHER, edit=lambda m: est[m["seq"]])
    return dst


# ------------------------------------------------------------ the record
def test_every_recording_the_project_writes_names_its_numeric_platform(tmp_path, capsys):
    here = numeric_platform()
    assert set(here) == {"numpy", "blas", "lapack", "simd", "libc", "python", "machine", "kernel"}
    assert all(isinstance(v, str) and v for v in here.values())
    sim = tmp_path / "sim.mcap"
    write_simulation(sim, generate(paper_system(), 200, 0.025, seed=1), with_estimates=True, seed=1, system="paper")
    direct = tmp_path / "direct.mcap"
    with Recorder(direct, metadata=make_metadata((1, 1, 2), {}, platform="forged")) as rec:
        rec.write_sample("p", "u", 0, 0, 1.0)
        rec.write_sample("p", "y", 0, 0, 1.0)
    out = tmp_path / "replayed.mcap"
    assert run_cli(["replay", sim, "--output", out], capsys)[0] == 0
    for path in (sim, direct, out):
        assert read_recording(path).meta_json("platform") == here, path  # the writer's own, never a passed one


def test_replay_shows_the_recorded_platform(other_platform, capsys):
    rc, out, err = run_cli(["replay", other_platform], capsys)
    assert rc == 0 and f"recorded on: {describe(OTHER)}" in out


def test_platform_records_are_the_same_only_when_complete_and_equal():
    here = numeric_platform()
    assert same_platform(here, dict(here)) and not same_platform(here, OTHER)
    assert not same_platform(None, here) and not same_platform({}, {})
    partial = {k: v for k, v in here.items() if k != "simd"}
    assert not same_platform(partial, partial)
    assert choose_rule(here, here).exact and not choose_rule(OTHER, here).exact
    assert "another numeric platform" in choose_rule(OTHER, here).reason and "blas" in choose_rule(OTHER, here).reason
    assert "names no numeric platform" in choose_rule(None, here).reason
    assert choose_rule(OTHER, here, exact=True).exact and choose_rule(here, here, rtol=1e-3).rtol == 1e-3


# ------------------------------------------------------- the comparison
def test_own_platform_compares_byte_for_byte(tmp_path):
    path = tmp_path / "here.mcap"
    write_simulation(path, generate(paper_system(), 600, 0.025, seed=2), with_estimates=True, seed=2, system="paper")
    res = replay(path, compare=True)
    assert res.ok and res.rule.exact and "this numeric platform" in res.rule.reason
    one_ulp = tmp_path / "ulp.mcap"
    rewrite(path, one_ulp, platform=numeric_platform(),
            edit=lambda m: dict(m, a=[np.nextafter(m["a"][0], 0.0), *m["a"][1:]]) if m["seq"] == 299 else m)
    res = replay(one_ulp, compare=True)
    assert not res.ok and (res.mismatch.seq, res.mismatch.field) == (299, "a[0]")


def test_last_bit_differences_pass_the_tolerance_and_fail_exactly(other_platform, capsys):
    rc, out, err = run_cli(["replay", other_platform, "--compare"], capsys)
    assert rc == 0, err
    assert "compared 1000 recorded estimates: all within the tolerance" in out
    lines = [ln for ln in err.splitlines() if "comparing within" in ln]
    assert len(lines) == 1 and "another numeric platform" in lines[0] and f"{DEFAULT_RTOL:g}" in lines[0]
    rc, out, err = run_cli(["replay", other_platform, "--compare", "--exact"], capsys)
    assert rc == 1 and "differs: recorded" in err  # the perturbation is real
    rc, out, err = run_cli(["replay", other_platform, "--compare", "--tolerance", "1e-12"], capsys)
    assert rc == 1 and "by more than the tolerance" in err


def test_the_perturbation_moves_estimates_as_far_as_kernels_do(ulp_perturbed_estimates):
    """Measured kernel-to-kernel differences reach 3.3e-6 of the scale (docs/replay-tolerance.md)."""
    rec = read_recording(PAPER).plant().estimates
    est = ulp_perturbed_estimates(PAPER)
    worst = max(abs(a - b) / field_scale(f"{k}[{i}]", m, est[m["seq"]])
                for m in rec for k in ("a", "b", "gamma") for i, (a, b) in enumerate(zip(m[k], est[m["seq"]][k])))
    assert 1e-8 < worst < DEFAULT_RTOL


@pytest.mark.parametrize("where", ["here", "other"])
def test_one_part_in_1e4_of_any_field_of_a_late_estimate_fails(where, other_platform, tmp_path, capsys):
    src = PAPER if where == "here" else other_platform
    late = read_recording(src).plant().estimates[-3]
    fields = [(k, i) for k, v in late.items() if isinstance(v, list) for i, x in enumerate(v)
              if isinstance(x, float) and x != 0.0] + [(k, None) for k in ("sigma2", "error")]
    for k, i in fields:
        changed = dict(late)
        if i is None:
            changed[k] = late[k] * (1 + 1e-4)
        else:
            changed[k] = [x * (1 + 1e-4) if j == i else x for j, x in enumerate(late[k])]
        name = k if i is None else f"{k}[{i}]"
        x = late[k] if i is None else late[k][i]
        if abs(x) > field_scale(name, late, late) / 5:  # the documented reach of the rule
            assert tolerant_difference(late, changed) == (name, x, changed[k] if i is None else changed[k][i])
    tampered = tmp_path / "tampered.mcap"
    rewrite(src, tampered, platform=None if where == "other" else numeric_platform(),
            edit=lambda m: dict(m, gamma=[*m["gamma"][:2], m["gamma"][2] * (1 + 1e-4), *m["gamma"][3:]])
            if m["seq"] == late["seq"] else m)
    rc, out, err = run_cli(["replay", tampered, "--compare"], capsys)
    assert rc == 1 and f"seq {late['seq']}: field 'gamma[2]' differs" in err


def test_integers_and_nulls_must_match_exactly():
    m = {"n": 10, "stage": "iv", "a": [None, 1.0], "resets": 0}
    assert tolerant_difference(m, dict(m, n=11))[0] == "n"
    assert tolerant_difference(m, dict(m, stage="ls"))[0] == "stage"
    assert tolerant_difference(m, dict(m, a=[0.0, 1.0]))[0] == "a[0]"
    assert tolerant_difference(m, {k: v for k, v in m.items() if k != "resets"})[0] == "resets"
    assert tolerant_difference(m, dict(m, a=[None, 1.0 + 1e-12])) is None


@pytest.mark.parametrize("args, message", [
    (["--exact"], "go with --compare"),
    (["--compare", "--exact", "--tolerance", "1e-6"], "exclude each other"),
    (["--compare", "--tolerance", "0"], "between 0 and 1"),
    (["--compare", "--tolerance", "nan"], "between 0 and 1"),
])
def test_bad_comparison_options_are_one_line_errors(args, message, capsys):
    rc, out, err = run_cli(["replay", PAPER, *args], capsys)
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
