"""MCAP writer/reader: contract, official readers, bad input, killed writers."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.records import Chunk, Message, MessageIndex
from mcap.writer import Writer

from online_wiener import cli
from online_wiener.errors import DataError, RecordingError
from online_wiener.mcap_io import (
    ESTIMATE_SCHEMA,
    SAMPLE_SCHEMA,
    Recorder,
    _message_index,
    _Writer,
    closing_on_signals,
    encode,
    estimate_message,
    make_metadata,
    read_recording,
    sample_payload,
    write_simulation,
)
from online_wiener.contract import sample_payloads
from online_wiener.systems import generate, paper_system

ROOT = Path(__file__).resolve().parents[1]


def fake_estimate(i: int) -> dict:
    """A synthetic estimate dict with the fields of Estimate.to_dict()."""
    x = 1.0 / (i + 3)
    return {"n": i + 1, "stage": "ls" if i < 50 else "iv", "a": [-1.6 + x, 0.66 - x], "b": [0.36, -0.31 * x],
            "gamma": [-0.2 * x, 1.0, -2.0, 2.0, -1.0, 0.2], "sigma2": x * 1e-3, "error": math.sin(i) * 1e-2,
            "se_a": [x, x / 2], "se_b": [x / 3, x / 4], "se_gamma": [x, 0.0, x, x, x, x],
            "rejected": 0, "projections": i // 40, "resets": 0}


def write_fake(path: Path, n: int = 1000, plants=("p1",), every: int = 10, **kw) -> dict:
    """Record n u/y samples per plant (and an estimate every `every`); return the arrays written."""
    rng = np.random.default_rng(5)
    data = {}
    with Recorder(path, metadata=make_metadata((2, 2, 5), {"forgetting": 0.999}, note="test"), **kw) as rec:
        for p in plants:
            data[p] = (rng.uniform(-1, 1, n), rng.normal(size=n))
        for i in range(n):
            for p in plants:
                u, y = data[p]
                rec.write_sample(p, "u", i, i * 1000, u[i], log_time=10 * i)
                rec.write_sample(p, "y", i, i * 1000, y[i], log_time=10 * i + 1)
                if (i + 1) % every == 0:
                    rec.write_estimate(p, fake_estimate(i), i, i * 1000, log_time=10 * i + 2)
    return data


def raw_mcap(path: Path, channels: dict, messages: list, metadata: dict | None = None) -> None:
    """Write an MCAP file directly with the mcap writer (for foreign and malformed recordings).

    channels: topic -> (schema_name, schema_encoding, schema_bytes, message_encoding);
    messages: (topic, payload bytes, publish_time).
    """
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(library="another-tool")
        if metadata is not None:
            w.add_metadata("online-wiener", metadata)
        ids = {}
        for t, (sname, senc, sdata, menc) in channels.items():
            sid = w.register_schema(sname, senc, sdata) if senc else 0
            ids[t] = w.register_channel(t, menc, sid)
        for k, (t, payload, pt) in enumerate(messages):
            w.add_message(ids[t], log_time=k, data=payload, publish_time=pt)
        w.finish()


JS = ("online_wiener.Sample", "jsonschema", json.dumps(SAMPLE_SCHEMA).encode(), "json")


def run_cli(argv, capsys):
    rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc, err):
    assert rc == 2
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err


# ------------------------------------------------------------------ encoding
def test_sample_payload_is_the_canonical_encoding():
    for v in (0.0, -0.0, 1e-300, -1.7976931348623157e308, 0.1, 1 / 3, float("nan"), float("inf"), 7.0):
        msg = {"value": v, "t": 123, "seq": 4}
        assert sample_payload(4, 123, v) == encode(msg)
        back = json.loads(sample_payload(4, 123, v))
        if math.isfinite(v):
            assert back["value"] == v and math.copysign(1, back["value"]) == math.copysign(1, v)
        else:
            assert back["value"] is None
    assert sample_payload(1, 2, 7) == b'{"seq":1,"t":2,"value":7.0}'
    values = [0.0, -0.0, 1 / 3, float("nan"), -float("inf"), float("inf"), 5e-324, 7, np.float64(2.5)]
    seqs, ts = list(range(3, 12)), [1000 * k for k in range(8)] + [2**63 - 1]
    assert sample_payloads(seqs, ts, values) == [sample_payload(s, t, v) for s, t, v in zip(seqs, ts, values)]


def test_message_index_records_are_those_of_the_mcap_package():
    for cid, records in ((1, []), (2, [(5, 0)]), (65535, [(2**64 - 1, 7), (0, 2**63), (123456789, 42)])):
        flat = [v for rec in records for v in rec]
        assert _message_index(cid, flat) == _Writer._bytes(MessageIndex(channel_id=cid, records=records))


def test_estimate_message_is_flat_json_without_nan():
    est = fake_estimate(7)
    est["sigma2"] = float("nan")
    est["se_a"] = np.array([np.inf, 0.5])
    msg = estimate_message(est, seq=7, t=7000)
    data = encode(msg)
    assert b"NaN" not in data and b"Infinity" not in data
    back = json.loads(data)
    assert back["sigma2"] is None and back["se_a"] == [None, 0.5]
    assert set(ESTIMATE_SCHEMA["required"]) <= set(back)
    assert set(back) <= set(ESTIMATE_SCHEMA["properties"])
    # the schema says null stands for non-finite numbers
    assert ESTIMATE_SCHEMA["properties"]["sigma2"]["type"] == ["number", "null"]
    assert ESTIMATE_SCHEMA["properties"]["a"]["items"]["type"] == ["number", "null"]
    assert SAMPLE_SCHEMA["properties"]["value"]["type"] == ["number", "null"]
    # deterministic: same content in another key order gives the same bytes
    assert encode(dict(reversed(list(msg.items())))) == data


# ------------------------------------------------------- official readers
def test_files_read_by_the_official_python_reader_with_crc_validation(tmp_path):
    path = tmp_path / "two.mcap"
    data = write_fake(path, n=3000, plants=("p1", "p2"), chunk_size=8 * 1024)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 2 * (2 * 3000 + 300)
        assert summary.statistics.chunk_count > 10
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        assert {s.name: s.encoding for s in summary.schemas.values()} == {
            "online_wiener.Sample": "jsonschema", "online_wiener.Estimate": "jsonschema"}
        topics = sorted(c.topic for c in summary.channels.values())
        assert topics == ["wiener/p1/estimate", "wiener/p1/u", "wiener/p1/y",
                          "wiener/p2/estimate", "wiener/p2/u", "wiener/p2/y"]
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        got: dict = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            m = json.loads(message.data)
            assert message.publish_time == m["t"]
            assert message.sequence == m["seq"]
            got.setdefault(channel.topic, []).append(m)
    with open(path, "rb") as f:
        meta = list(make_reader(f).iter_metadata())
    assert [m.name for m in meta] == ["online-wiener"]
    md = meta[0].metadata
    assert md["prefix"] == "wiener" and json.loads(md["orders"]) == [2, 2, 5]
    assert json.loads(md["options"]) == {"forgetting": 0.999} and md["note"] == "test"
    assert [m["value"] for m in got["wiener/p2/u"]] == data["p2"][0].tolist()
    assert [m["seq"] for m in got["wiener/p1/estimate"]] == list(range(9, 3000, 10))
    # the streaming reader validates the chunk and data-section CRCs end to end
    with open(path, "rb") as f:
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))
    assert n == summary.statistics.message_count
    # and our reader agrees
    rec = read_recording(path)
    assert not rec.truncated and rec.stopped_at is None
    assert rec.orders == (2, 2, 5) and rec.options == {"forgetting": 0.999} and rec.prefix == "wiener"
    for p in ("p1", "p2"):
        assert rec.plants[p].u.tolist() == data[p][0].tolist()
        assert rec.plants[p].y.tolist() == data[p][1].tolist()
        assert rec.plants[p].estimates == got[f"wiener/{p}/estimate"]
        assert all(v == 0 for v in rec.plants[p].counts.values())


def test_a_corrupted_chunk_fails_the_official_crc_check_and_stops_our_reader(tmp_path):
    path = tmp_path / "c.mcap"
    write_fake(path, n=2000, chunk_size=8 * 1024)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ci = summary.chunk_indexes[3]
    raw = bytearray(path.read_bytes())
    # flip a byte in the compressed data of the 4th chunk (past its header fields)
    raw[ci.chunk_start_offset + ci.chunk_length - 10] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with open(bad, "rb") as f, pytest.raises(Exception):
        list(make_reader(f, validate_crcs=True).iter_messages())
    rec = read_recording(bad)
    assert rec.truncated and f"byte {ci.chunk_start_offset}" in rec.stopped_at
    full = read_recording(path).plant()
    got = rec.plant()
    assert 0 < got.n < full.n and got.y.tolist() == full.y[: got.n].tolist()


@pytest.mark.integration
def test_typescript_reader_reads_our_files(tmp_path):
    node = shutil.which("node")
    tsdir = ROOT / "benchmarks" / "ts_reader"
    if node is None:
        pytest.skip("node is not installed")
    if not (tsdir / "node_modules" / "@mcap" / "core").is_dir() or not (
            tsdir / "node_modules" / "@foxglove" / "wasm-zstd").is_dir():
        pytest.skip("@mcap/core is not installed: run `npm install` in benchmarks/ts_reader")
    path = tmp_path / "ts.mcap"
    write_fake(path, n=2500, plants=("p1", "p2"), chunk_size=8 * 1024)
    out = subprocess.run([node, str(tsdir / "read.js"), str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    ours = read_recording(path)
    for mode in ("indexed", "stream"):
        topics = res[mode]["topics"]
        for p, _pdata in ours.plants.items():
            for kind, n, first, last in (("u", 2500, 0, 2499), ("y", 2500, 0, 2499), ("estimate", 250, 9, 2499)):
                t = topics[f"wiener/{p}/{kind}"]
                assert (t["count"], t["firstSeq"], t["lastSeq"], t["nonIncreasing"]) == (n, first, last, 0)
    assert res["stream"]["done"] is True
    assert res["indexed"]["statisticsMessageCount"] == ours.message_count
    assert res["indexed"]["metadata"] == ours.metadata
    assert res["indexed"]["library"] == ours.library


# ------------------------------------------------------------- recorder
def test_recorder_flush_makes_complete_chunks_readable_while_open(tmp_path):
    path = tmp_path / "open.mcap"
    rec = Recorder(path, metadata={}, flush_interval=0.0)
    try:
        for i in range(500):
            rec.write_sample("p", "u", i, i, i * 0.5)
            rec.write_sample("p", "y", i, i, -i * 0.5)
        part = read_recording(path)  # the writer is still open: no summary yet
        assert part.truncated and "summary section is missing" in part.stopped_at
        assert part.plant().n == 500  # flush_interval 0: every message is flushed
    finally:
        rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecordingError):
        rec.write_sample("p", "u", 500, 500, 1.0)
    done = read_recording(path)
    assert not done.truncated and done.plant().n == 500 and done.metadata["version"]


def test_recorder_rejects_bad_arguments(tmp_path):
    with Recorder(tmp_path / "x.mcap", metadata={}) as rec:
        with pytest.raises(DataError):
            rec.write_sample("p", "v", 0, 0, 1.0)
        with pytest.raises(DataError):
            rec.write_sample("p", "u", -1, 0, 1.0)
        with pytest.raises(DataError):
            rec.write_sample("a/b", "u", 0, 0, 1.0)
        with pytest.raises(DataError):
            rec.write_sample("*", "u", 0, 0, 1.0)
        # times outside MCAP's unsigned 64-bit nanoseconds: refused before anything is written
        rec.write_pairs("p", [0, 1], [0, 10], [0.5, 0.25], [1, 11], [1.5, 1.25], log_times=[7, 8])
        for bad in ({"log_time": -1}, {"log_time": 1 << 64}):
            with pytest.raises(DataError):
                rec.write_sample("p", "u", 2, 20, 1.0, **bad)
            with pytest.raises(DataError):
                rec.write_estimate("p", fake_estimate(2), 2, 20, **bad)
        with pytest.raises(DataError):
            rec.write_sample("p", "u", 2, 1 << 64, 1.0)
        with pytest.raises(DataError):
            rec.write_pairs("p", [2, 3], [20, 30], [0.5, 0.5], [21, 1 << 64], [0.5, 0.5])
        with pytest.raises(DataError):
            rec.write_pairs("p", [2, 3], [20, 30], [0.5, 0.5], [21, 31], [0.5, 0.5], log_times=[9, -1])
        assert rec.message_count == 4
    with open(tmp_path / "x.mcap", "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert [(m.log_time, m.sequence) for _, _, m in reader.iter_messages(log_time_order=False)] == \
            [(7, 0), (7, 0), (8, 1), (8, 1)]
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 4
        assert (summary.statistics.message_start_time, summary.statistics.message_end_time) == (7, 8)


def test_write_pairs_writes_what_write_sample_writes(tmp_path):
    rng = np.random.default_rng(3)
    u, y = rng.normal(size=300).tolist(), rng.normal(size=300).tolist()
    u[7] = float("nan")  # written as null, read back as a non-finite sample
    seq = list(range(300))
    tu, ty = [1000 * s for s in seq], [1000 * s + 3 for s in seq]
    one, many = tmp_path / "one.mcap", tmp_path / "many.mcap"
    with Recorder(one, metadata={}, chunk_size=2048) as rec:
        for k in seq:
            rec.write_sample("p", "u", seq[k], tu[k], u[k], log_time=5)
            rec.write_sample("p", "y", seq[k], ty[k], y[k], log_time=5)
    with Recorder(many, metadata={}, chunk_size=2048) as rec:
        for a in range(0, 300, 37):
            rec.write_pairs("p", seq[a:a + 37], tu[a:a + 37], u[a:a + 37], ty[a:a + 37], y[a:a + 37],
                            log_times=[5] * len(seq[a:a + 37]))
        assert rec.message_count == 600
        with pytest.raises(DataError):
            rec.write_pairs("p", [1, 2], [0], [0.0], [0], [0.0])
        with pytest.raises(DataError):
            rec.write_pairs("p", [-1], [0], [0.0], [0], [0.0])
        assert rec.message_count == 600  # nothing written by a refused call
    msgs = []
    for path in (one, many):
        with open(path, "rb") as f:
            msgs.append([(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                         for _, c, m in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)])
    assert msgs[0] == msgs[1] and len(msgs[0]) == 600
    single = tmp_path / "single.mcap"  # pair by pair: the same bytes, chunks closed at the same messages
    with Recorder(single, metadata={}, chunk_size=2048) as rec:
        for k in seq:
            rec.write_pairs("p", seq[k:k + 1], tu[k:k + 1], u[k:k + 1], ty[k:k + 1], y[k:k + 1], log_times=[5])
    assert single.read_bytes() == many.read_bytes()
    with pytest.raises(RecordingError):
        rec.write_pairs("p", [0], [0], [0.0], [0], [0.0])


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(), reason="signals need the main thread")
def test_closing_on_signals_restores_handlers():
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with pytest.raises(SystemExit) as exc:
        with closing_on_signals():
            assert signal.getsignal(signal.SIGTERM) is not before[0]
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
    assert exc.value.code == 128 + signal.SIGTERM
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


# ------------------------------------------------------------- bad input
def test_not_an_mcap_file(tmp_path, capsys):
    for name, content in (("text.mcap", b"u,y\n1,2\n"), ("empty.mcap", b""),
                          ("magic_only.mcap", b"\x89MCAP0\r\n"), ("garbage.mcap", b"\x89MCAP0\r\n" + b"\x01" * 40)):
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(RecordingError, match="MCAP file"):
            read_recording(p)
        rc, out, err = run_cli(["replay", p], capsys)
        assert_one_line_error(rc, err)
        assert "MCAP file" in err
    rc, out, err = run_cli(["replay", tmp_path / "missing.mcap"], capsys)
    assert_one_line_error(rc, err)


def test_truncated_file_keeps_complete_chunks_and_says_where_it_stopped(tmp_path, capsys):
    path = tmp_path / "full.mcap"
    write_fake(path, n=4000, chunk_size=8 * 1024)
    full = read_recording(path)
    raw = path.read_bytes()
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    seen = []
    # cut inside a chunk, exactly at a chunk boundary, inside the summary, just before the end magic
    mid = chunks[len(chunks) // 2]
    for cut in (20, chunks[0].chunk_start_offset):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(raw[:cut])
        with pytest.raises(RecordingError, match="header" if cut == 20 else "incomplete"):
            read_recording(p)
    for cut in (mid.chunk_start_offset + mid.chunk_length // 2, mid.chunk_start_offset, len(raw) - 200,
                len(raw) - 3):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(raw[:cut])
        rec = read_recording(p)
        assert rec.truncated, cut
        assert rec.stopped_at.startswith("byte ") and f"of {cut}" in rec.stopped_at
        got = rec.plant()
        assert got.u.tolist() == full.plant().u[: got.n].tolist()
        assert got.seq.tolist() == list(range(got.n))
        assert got.estimates == full.plant().estimates[: len(got.estimates)]
        seen.append(got.n)
        if cut == mid.chunk_start_offset + mid.chunk_length // 2:
            # exactly the messages of the chunks before the cut chunk are recovered
            with open(path, "rb") as f:
                n_before = 0
                for r in StreamReader(f, emit_chunks=True).records:
                    if isinstance(r, Chunk):
                        if f.tell() > cut:
                            break
                        n_before += sum(isinstance(x, Message) for x in breakup_chunk(r))
            assert rec.message_count == n_before > 0
            assert "inside a chunk" in rec.stopped_at
    assert seen[2] == seen[3] == 4000  # cut in the summary: all data is there
    assert 0 < seen[0] == seen[1] < 4000  # both cuts drop the chunk at the cut and what follows
    # the CLI replays what is complete and says where it stopped
    p = tmp_path / f"cut{mid.chunk_start_offset}.mcap"
    rc, out, err = run_cli(["replay", p, "--orders", 1, 1, 2, "--json"], capsys)
    assert rc == 0 and "Traceback" not in err
    assert "incomplete" in err and f"byte {mid.chunk_start_offset}" in err
    assert json.loads(out)["n"] == seen[1]


def test_missing_u_or_y_channel(tmp_path, capsys):
    for missing in ("u", "y"):
        keep = "y" if missing == "u" else "u"
        p = tmp_path / f"no_{missing}.mcap"
        raw_mcap(p, {f"wiener/p/{keep}": JS},
                 [(f"wiener/p/{keep}", sample_payload(i, i, 0.1 * i), i) for i in range(10)])
        with pytest.raises(RecordingError, match=f"no {missing} channel"):
            read_recording(p)
        rc, out, err = run_cli(["replay", p, "--orders", 1, 1, 2], capsys)
        assert_one_line_error(rc, err)
        assert f"no {missing} channel" in err
    p = tmp_path / "none.mcap"
    raw_mcap(p, {"/tf": JS}, [("/tf", b"{}", 0)])
    rc, out, err = run_cli(["replay", p, "--orders", 1, 1, 2], capsys)
    assert_one_line_error(rc, err)


def test_unknown_schema(tmp_path, capsys):
    cases = {
        "protobuf": ("pkg.Sample", "protobuf", b"\x0a\x00", "protobuf"),
        "noschema": ("", "", b"", "json"),
        "jsonschema_without_value": ("other.Thing", "jsonschema", json.dumps(
            {"type": "object", "properties": {"seq": {}, "t": {}, "x": {}}}).encode(), "json"),
        "cbor": ("online_wiener.Sample", "jsonschema", json.dumps(SAMPLE_SCHEMA).encode(), "cbor"),
    }
    for name, spec in cases.items():
        p = tmp_path / f"{name}.mcap"
        raw_mcap(p, {"wiener/p/u": spec, "wiener/p/y": JS},
                 [("wiener/p/y", sample_payload(0, 0, 0.5), 0)])
        with pytest.raises(RecordingError, match="unknown schema"):
            read_recording(p)
        rc, out, err = run_cli(["replay", p, "--orders", 1, 1, 2], capsys)
        assert_one_line_error(rc, err)
        assert "unknown schema" in err
    # a foreign JSON schema that declares seq, t and value is accepted
    foreign = ("their.Sample", "jsonschema", json.dumps(
        {"type": "object", "properties": {"seq": {}, "t": {}, "value": {}, "unit": {}}}).encode(), "json")
    p = tmp_path / "foreign.mcap"
    raw_mcap(p, {"robot/arm/u": foreign, "robot/arm/y": foreign},
             [(f"robot/arm/{k}", sample_payload(i, i, 0.25 * i), i) for i in range(5) for k in "uy"])
    rec = read_recording(p)
    assert rec.foreign and rec.orders is None and rec.plant("arm").y.tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]


def test_out_of_order_and_duplicate_seq_are_counted_and_ordered(tmp_path):
    order = [0, 1, 2, 5, 3, 4, 4, 6, 7, 1, 8, 9]  # 5 early; 4 and 1 duplicated
    p = tmp_path / "ooo.mcap"
    with Recorder(p, metadata={}) as rec:
        for k, s in enumerate(order):
            rec.write_sample("p", "u", s, s * 10, s + 0.5 + (100 if k == 6 else 0))
        for s in range(10):
            rec.write_sample("p", "y", s, s * 10, -s)
    d = read_recording(p).plant()
    assert d.seq.tolist() == list(range(10))
    assert d.u.tolist() == [s + 0.5 for s in range(10)]  # the first of the duplicates wins
    assert d.counts["duplicates"] == 2
    assert d.counts["out_of_order"] == 2  # 3 and 4 came after 5
    assert d.counts["gaps"] == 0 and d.segment_starts == []


def test_nonfinite_and_invalid_values_are_counted_and_leave_a_gap(tmp_path):
    p = tmp_path / "nan.mcap"
    msgs = []
    for s in range(20):
        msgs.append(("wiener/p/u", sample_payload(s, s, 0.1 * s), s))
        y = f'{{"seq":{s},"t":{s},"value":{0.2 * s}}}'.encode()
        if s == 5:
            y = b'{"seq":5,"t":5,"value":NaN}'  # what a careless JSON writer produces
        elif s == 6:
            y = b'{"seq":6,"t":6,"value":null}'
        elif s == 7:
            y = b'{"seq":7,"t":7,"value":Infinity}'
        elif s == 12:
            y = b'{"seq":12,"t":12,"value":"0.5"}'  # wrong type
        elif s == 13:
            y = b'not json'
        elif s == 14:
            y = b'[1, 2]'
        msgs.append(("wiener/p/y", y, s))
    msgs.append(("wiener/p/y", b'{"seq":-3,"t":0,"value":1.0}', 0))
    msgs.append(("wiener/p/y", b'{"seq":3.0,"t":0,"value":1.0}', 0))
    msgs.append(("wiener/p/estimate", b'{"n": 1}', 0))
    est_js = ("online_wiener.Estimate", "jsonschema", json.dumps(ESTIMATE_SCHEMA).encode(), "json")
    raw_mcap(p, {"wiener/p/u": JS, "wiener/p/y": JS, "wiener/p/estimate": est_js}, msgs)
    d = read_recording(p).plant()
    assert d.counts["nonfinite"] == 3
    assert d.counts["invalid"] == 5
    assert d.counts["invalid_estimates"] == 1
    assert d.counts["unpaired"] == 6  # u at 5, 6, 7, 12, 13, 14 has no y
    assert d.seq.tolist() == [0, 1, 2, 3, 4, 8, 9, 10, 11, 15, 16, 17, 18, 19]
    assert d.counts["gaps"] == 2 and d.segment_starts == [5, 9]
    assert any("3 nonfinite" in line for line in d.problems())


def test_sample_values_decode_as_json_does_in_every_spelling(tmp_path):
    # canonical payloads take a fast path; every other spelling goes through json: same values either way
    spellings = [b'{"seq":%d,"t":%d,"value":1}', b'{"seq":%d,"t":%d,"value":-0.0}',
                 b'{"seq":%d,"t":%d,"value":2.5e-300}', b'{"seq":%d,"t":%d,"value":1E+2}',
                 b'{"seq":%d,"t":%d,"value":0.1}', b'{"t":%d,"seq":%d,"value":0.1}',
                 b'{ "seq": %d, "t": %d, "value": 3.25 }', b'{"seq":%d,"t":%d,"value":-7}',
                 b'{"seq":%d,"t":%d,"value":1e400}', b'{"seq":%d,"t":%d,"value":01}',
                 b'{"seq":%d,"t":%d,"value":1.}', b'{"seq":%d,"t":%d,"value":.5}']
    p = tmp_path / "spell.mcap"
    msgs, want = [], {}
    for s, form in enumerate(spellings):
        y = form % (s, s)
        msgs.append(("wiener/p/u", sample_payload(s, s, 0.5), s))
        msgs.append(("wiener/p/y", y, s))
        try:
            v = json.loads(y)["value"]
        except ValueError:
            continue
        if math.isfinite(v):
            want[s] = float(v)
    raw_mcap(p, {"wiener/p/u": JS, "wiener/p/y": JS}, msgs)
    d = read_recording(p).plant()
    got = dict(zip(d.seq.tolist(), d.y.tolist()))
    assert got.keys() == want.keys()
    assert all(math.copysign(1.0, got[s]) == math.copysign(1.0, want[s]) and got[s] == want[s] for s in want)
    assert d.counts["nonfinite"] == 1 and d.counts["invalid"] == 3  # 1e400; 01, 1., .5


def test_time_range_and_plant_selection(tmp_path):
    p = tmp_path / "two.mcap"
    write_fake(p, n=1000, plants=("a", "b"))
    with pytest.raises(RecordingError, match="choose one"):
        read_recording(p).plant()
    with pytest.raises(RecordingError, match="no plant 'c'"):
        read_recording(p, plant="c")
    rec = read_recording(p, plant="b", start=200e-6, end=300e-6)  # t = seq * 1 us
    d = rec.plant()
    assert list(rec.plants) == ["b"]
    assert d.seq.tolist() == list(range(200, 300))
    assert [m["seq"] for m in d.estimates] == list(range(209, 300, 10))


def test_invalid_metadata_is_an_error(tmp_path):
    p = tmp_path / "md.mcap"
    raw_mcap(p, {"wiener/p/u": JS, "wiener/p/y": JS},
             [(f"wiener/p/{k}", sample_payload(0, 0, 0.1), 0) for k in "uy"],
             metadata={"orders": "[2, 2]", "prefix": "wiener"})
    with pytest.raises(RecordingError, match="metadata"):
        read_recording(p)


# --------------------------------------------------------- killed writers
CYCLE = 20_000  # the writer child repeats this many generated samples


def _start_writer(path: Path, samples: int, size: int) -> subprocess.Popen:
    """A writer that runs until it is stopped (``tests/writer_child.py``), started and ready.

    Returns once it has written ``samples`` samples and ``size`` bytes are on disk; it is then
    certainly still writing, however fast the machine is.
    """
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("writer_child.py")), str(path),
                             str(samples), str(size), str(CYCLE)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # blocks until "ready", or "" when the writer died
    if line.strip() != "ready":
        proc.kill()
        proc.wait()
        pytest.fail(f"writer exited early with {proc.returncode}: {proc.stderr.read()}")
    return proc


def _stop(proc: subprocess.Popen, sig: int) -> str:
    """Send ``sig``, wait for the exit, return stderr; the process is gone afterwards whatever happens."""
    try:
        proc.send_signal(sig)
        proc.wait(timeout=20)
        return proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def _expected(n: int) -> tuple[list[float], list[float]]:
    """The values ``tests/writer_child.py`` writes for samples ``0..n-1``."""
    truth = generate(paper_system(), CYCLE, 0.025, seed=3)
    idx = np.arange(n) % CYCLE
    return truth.u[idx].tolist(), truth.y[idx].tolist()


@pytest.mark.integration
def test_sigkill_leaves_the_complete_chunks_readable(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = _start_writer(path, 30_000, 200_000)
    _stop(proc, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(path)
    assert rec.truncated and rec.stopped_at
    d = rec.plant("paper")
    assert d.n >= 1000
    assert d.seq.tolist() == list(range(d.n))
    u, y = _expected(d.n)
    assert d.u.tolist() == u and d.y.tolist() == y
    assert rec.orders == (2, 2, 5) and rec.metadata["system"] == "paper"
    # exactly the messages of the complete chunks, counted with the official stream reader
    size = path.stat().st_size
    n_complete = 0
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
                if isinstance(r, Chunk) and f.tell() <= size:
                    n_complete += sum(isinstance(x, Message) for x in breakup_chunk(r, validate_crc=True))
        except Exception:
            pass
    assert rec.message_count == n_complete == 2 * d.n + d.counts["unpaired"]
    assert d.counts["unpaired"] <= 1  # at most a u_i whose y_i was in the next chunk


@pytest.mark.integration
def test_sigterm_leaves_a_complete_file_with_a_summary(tmp_path):
    path = tmp_path / "term.mcap"
    proc = _start_writer(path, 30_000, 100_000)
    err = _stop(proc, signal.SIGTERM)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    with open(path, "rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    rec = read_recording(path)
    assert not rec.truncated and rec.stopped_at is None
    d = rec.plant()
    assert summary.statistics.message_count == 2 * d.n + d.counts["unpaired"] and d.n >= 30_000
    assert d.y.tolist() == _expected(d.n)[1]


def test_write_simulation_without_estimates_is_deterministic(tmp_path):
    d = generate(paper_system(), 300, 0.025, seed=2)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_simulation(a, d, with_estimates=False, seed=2, system="paper")
    write_simulation(b, d, with_estimates=False, seed=2, system="paper")
    assert a.read_bytes() == b.read_bytes()
    rec = read_recording(a)
    p = rec.plant("paper")
    assert p.t.tolist() == [i * 1_000_000 for i in range(300)]
    assert p.u.tolist() == d.u.tolist() and p.y.tolist() == d.y.tolist() and p.estimates == []
    assert rec.meta_json("truth")[0]["model"] == paper_system().to_dict()
    assert rec.meta_json("sigma") == 0.025 and rec.meta_json("seed") == 2
