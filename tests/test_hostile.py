"""Hostile input and faults: each attack of a peer on the Zenoh network or of a stranger's file.

Every live test runs the service in a subprocess behind a router on a free
loopback port, runs one attack beside a legitimate plant ``legit`` and checks
that ``legit`` loses nothing (every sample fed, no gap, its final estimate
equal to an independent ``OnlineIdentifier`` run over the same samples) and is
answered only by itself (one status reply, from ``legit``).  Waits are poll
loops with deadlines on observable conditions, never sleeps before an assert.
The file attacks run the command line on crafted MCAP files and check for a
one-line exit 2 (or a counted, partial read) within a memory bound.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import threading
import time

import lz4.frame
import pytest
import zstandard
from mcap.writer import CompressionType, Writer

from servicetools import DEADLINE, ClientSession, Service, wait_until
from online_wiener import cli
from online_wiener.contract import SAMPLE_SCHEMA, encode, estimate_message, sample_payload
from online_wiener.mcap_io import Recorder, make_metadata, read_recording
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system
from online_wiener.transport import (
    batch_payload,
    wait_matching,
)

N = 2000  # samples of the legitimate plant
pytestmark = pytest.mark.integration


# ------------------------------------------------------------------ helpers
class Client(ClientSession):
    """A zenoh-python client session of the test (publishers, estimate subscriber, queries)."""

    def __init__(self, ep):
        super().__init__(ep)
        self.estimates: dict[str, list[bytes]] = {}

    def publisher(self, keyexpr):
        return self.blocking_publisher(keyexpr)

    def pubs(self, plant):
        pu, py = self.publisher(f"wiener/{plant}/u"), self.publisher(f"wiener/{plant}/y")
        assert wait_matching([pu, py], DEADLINE), "the service did not subscribe"
        return pu, py

    def subscribe_estimates(self):
        def on(sample):
            with self._lock:
                self.estimates.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())

        self.ents.append(self.session.declare_subscriber("wiener/legit/estimate", on))

    def got(self):
        with self._lock:
            return {k: list(v) for k, v in self.estimates.items()}

    def query(self, keyexpr, timeout=5.0):
        return [json.loads(r.ok.payload.to_bytes()) for r in self.session.get(keyexpr, timeout=timeout)
                if r.ok is not None]

    def wait_status(self, plant, cond, what, timeout=DEADLINE):
        return self.wait_for(lambda: (self.query(f"wiener/{plant}/status") or [None])[0], cond, what, timeout)


@pytest.fixture(scope="module")
def data():
    return generate(paper_system(), N, 0.025, seed=11)


def send(pu, py, d, seqs, t0=1_000_000_000):
    for s in seqs:
        pu.put(sample_payload(s, t0 + s * 1000, d.u[s]))
        py.put(sample_payload(s, t0 + s * 1000, d.y[s]))


def expected_final(d, every=10):
    """The estimate message the service must publish last for ``legit`` (independent run)."""
    ident = OnlineIdentifier(2, 2, 5)
    est = ident.update_many(d.u[:N], d.y[:N])
    return encode(estimate_message(est, N - 1, 1_000_000_000 + (N - 1) * 1000))


def check_legit(cl, d, svc, extra=None):
    """``legit`` lost nothing and is answered only by itself; SIGTERM exits 0 with its exact final estimate."""
    st = cl.wait_status("legit", lambda s: s["fed"] == N, "every legit sample fed")
    assert st["gaps"] == 0 and st["gap_samples"] == 0 and st["rejected"] == 0 and st["duplicates"] == 0, st
    replies = cl.query("wiener/legit/status")
    assert len(replies) == 1 and replies[0]["plant"] == "legit"
    if extra is not None:
        extra(st, svc)
    rc, secs = svc.terminate_timed()
    assert rc == 0, svc.log()
    assert "Traceback" not in svc.log() and "FATAL" not in svc.log()
    want = expected_final(d)
    wait_until(lambda: want in cl.got().get("wiener/legit/estimate", []), what="the exact final estimate")
    assert set(cl.got()) == {"wiener/legit/estimate"}
    return st


def legit_run(router, tmp_path, d, attack, *args, extra=None, during=None):
    """Start the service, run ``attack(client)``, send legit's samples, check legit (see check_legit)."""
    svc = Service(tmp_path, "--connect", router, "--plant", "*", *args)
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("legit")
        attack(cl)
        send(pu, py, d, range(N))
        if during is not None:
            during(cl)
        return svc, check_legit(cl, d, svc, extra)
    finally:
        cl.close()
        svc.kill()


# --------------------------------------------------------------- 1. one-sided batch
def test_one_sided_batch_does_not_stall_the_other_plants(router, tmp_path, data):
    def attack(cl):
        pu = cl.publisher("wiener/evil/u")
        wait_matching([pu], DEADLINE)
        for k in range(4):  # 4 x 65536 u values, no y: far more than the window
            pu.put(batch_payload(k * 65536, 0, 1000, [0.5] * 65536))

    def extra(st, svc):
        evil = cl_query_status(router, "evil")
        assert evil["samples"]["u"] == 4 * 65536 and evil["pending"] <= 2 * 16384 and evil["fed"] == 0

    legit_run(router, tmp_path, data, attack, extra=extra)


def cl_query_status(router, plant):
    cl = Client(router)
    try:
        return wait_until(lambda: (cl.query(f"wiener/{plant}/status") or [None])[0], what=f"status of {plant}")
    finally:
        cl.close()


def test_honest_batches_longer_than_half_the_window_are_fed(router, tmp_path, data):
    # batches of 1500 with a window of 2048: u and y of a take pair as they go
    svc = Service(tmp_path, "--connect", router, "--plant", "legit", "--window", "2048")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("legit")
        for a in range(0, N, 1000):
            vals = range(a, min(N, a + 1000))
            pu.put(batch_payload(a, 1_000_000_000 + a * 1000, 1000, [data.u[s] for s in vals]))
            py.put(batch_payload(a, 1_000_000_000 + a * 1000, 1000, [data.y[s] for s in vals]))
        check_legit(cl, data, svc)
    finally:
        cl.close()
        svc.kill()


# ------------------------------------------------------------- 2. huge integers
def test_a_5000_digit_seq_is_rejected_and_loses_nothing_else(router, tmp_path, data):
    def attack(cl):
        pu, py = cl.publisher("wiener/evil/u"), cl.publisher("wiener/evil/y")
        wait_matching([pu, py], DEADLINE)
        for _ in range(50):
            pu.put(b'{"seq":' + b"9" * 5000 + b',"t":0,"value":0.5}')
            py.put(b'{"seq":0,"t":' + b"1" * 4000 + b',"value":0.5}')
            py.put(b'[' * 100000)

    def extra(st, svc):
        evil = cl_query_status(router, "evil")
        assert evil["rejected"] == 150 and evil["errors"] == 0, evil

    legit_run(router, tmp_path, data, attack, extra=extra)


# ----------------------------------------------------------------- 3. wildcards
def test_wildcard_puts_never_become_plants(router, tmp_path, data):
    def attack(cl):
        for k in ("wiener/*/u", "wiener/*/y", "wiener/**/u", "wiener/x$*/y", "wiener/**/y"):
            p = cl.publisher(k)
            for s in range(20):
                p.put(sample_payload(s, 0, 1e6))

    def extra(st, svc):
        assert st["refused"]["invalid_names"] >= 80 and st["recording_error"] is None and st["recording"], st

    svc, st = legit_run(router, tmp_path, data, attack, "--record", str(tmp_path / "rec"), extra=extra)
    files = sorted((tmp_path / "rec").iterdir())
    rec = read_recording(files[-1])
    assert sorted(rec.plants) == ["legit"] and rec.plants["legit"].n == N


def test_a_recording_whose_plant_is_a_wildcard_is_refused(tmp_path, capsys):
    path = tmp_path / "star.mcap"
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("online_wiener.Sample", "jsonschema", json.dumps(SAMPLE_SCHEMA).encode())
        ids = {k: w.register_channel(f"wiener/*/{k}", "json", sid) for k in "uy"}
        for s in range(50):
            for k in "uy":
                w.add_message(ids[k], log_time=s, data=sample_payload(s, s, 0.5), publish_time=s)
        w.finish()
    rc = cli.main(["replay", str(path), "--rate", "10", "--connect", "tcp/127.0.0.1:1"])
    err = capsys.readouterr().err
    assert rc == 2 and "no <prefix>/<plant>/u and /y channels" in err and len(err.splitlines()) == 1


# -------------------------------------------------------------- 4. rotation flood
def test_restart_floods_rotate_at_most_once_per_hold_off(router, tmp_path, data):
    rec_dir = tmp_path / "rec"

    def attack(cl):
        pu, py = cl.publisher("wiener/evil/u"), cl.publisher("wiener/evil/y")
        wait_matching([pu, py], DEADLINE)
        for k in range(400):  # alternating numbering: a restart every message
            s = 0 if k % 2 else 1_000_000
            pu.put(sample_payload(s + k, 0, 0.5))
            py.put(sample_payload(s + k, 0, 0.5))

    def extra(st, svc):
        evil = cl_query_status(router, "evil")
        assert evil["restarts"] >= 100, evil
        assert evil["refused"]["rotations_deferred"] >= 100

    t0 = time.monotonic()
    legit_run(router, tmp_path, data, attack, "--record", str(rec_dir), "--rotate-min-s", "30", extra=extra)
    elapsed = time.monotonic() - t0
    files = sorted(rec_dir.iterdir())
    assert len(files) <= 2 + elapsed / 30
    for f in files:
        assert not read_recording(f).truncated


def test_a_rotation_before_any_message_leaves_no_empty_file(tmp_path):
    """A restart (or an age rotation) before the file holds a message keeps writing that file:
    no recording without samples is left behind; with a message the rotation happens."""
    from online_wiener.service.config import ServiceConfig
    from online_wiener.service.recording import ServiceRecording

    errors = []
    rec = ServiceRecording(ServiceConfig(record=str(tmp_path), plants=["p"]), lambda s: None, errors.append)
    rec.open(None)
    rec.rotate("restart of plant p", 100.0, [], lambda ps: None)
    assert rec.rotations == 0 and len(rec.files) == 1
    rec.rec.write_pairs("p", [0, 1], [0, 1000], [0.5, 0.6], [0, 1000], [0.1, 0.2])
    rec.rotate("restart of plant p", 200.0, [], lambda ps: None)
    assert rec.rotations == 1 and len(rec.files) == 2 and not errors
    rec.close()
    assert read_recording(rec.files[0]).plant("p").n == 2


# ------------------------------------------------------------- 5. file memory bombs
def _bomb_file(path, compression, declared=100, size=1 << 30):
    """An MCAP file whose one chunk declares ``declared`` bytes but decompresses to ``size``."""
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)
    w.start()
    sid = w.register_schema("online_wiener.Sample", "jsonschema", json.dumps(SAMPLE_SCHEMA).encode())
    ids = {k: w.register_channel(f"wiener/p/{k}", "json", sid) for k in "uy"}
    for s in range(10):
        for k in "uy":
            w.add_message(ids[k], log_time=s, data=sample_payload(s, s, 0.5), publish_time=s)
    w.finish()
    good = buf.getvalue()
    # a second chunk: zeros compressed (1 GiB -> tens of kB)
    if compression == "zstd":
        cobj = zstandard.ZstdCompressor(level=1).compressobj()
        parts = [cobj.compress(b"\0" * (1 << 24)) for _ in range(size >> 24)]
        data = b"".join(parts) + cobj.flush()
    else:
        comp = lz4.frame.LZ4FrameCompressor()
        parts = [comp.begin()] + [comp.compress(b"\0" * (1 << 24)) for _ in range(size >> 24)]
        data = b"".join(parts) + comp.flush()
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk

    b = RecordBuilder()
    Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0, uncompressed_crc=0,
          uncompressed_size=declared).write(b)
    chunk = b.end()
    # header + everything up to the data end of the good file, then the bomb chunk, then the rest
    cut = good.index(b"\x0f" + (4).to_bytes(8, "little"))  # DataEnd record (opcode 0x0f, length 4)
    path.write_bytes(good[:cut] + chunk + good[cut:])


def _child_peak_mb(args):
    """Run the command line in a child; (exit code, stderr, peak RSS of the child in MB).

    The peak is the child's own VmHWM: ``ru_maxrss`` also keeps the RSS the forking test
    worker had, which says nothing about the command.
    """
    code = ("import sys; from online_wiener.cli import main; rc = main(sys.argv[1:]); "
            "hwm = [ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM:')][0]; "
            "print('PEAK', hwm, file=sys.stderr); sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    lines = p.stderr.splitlines()
    peak = [int(x.split()[1]) for x in lines if x.startswith("PEAK")]
    return p.returncode, "\n".join(x for x in lines if not x.startswith("PEAK")), peak[0] / 1024 if peak else 0


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
@pytest.mark.parametrize("declared", [100, 1 << 40])
def test_a_chunk_bomb_is_refused_within_a_memory_bound(tmp_path, compression, declared):
    path = tmp_path / f"bomb-{compression}.mcap"
    _bomb_file(path, compression, declared=declared)
    assert path.stat().st_size < 8 << 20
    paths = ["--u", "wiener/p/u.value", "--y", "wiener/p/y.value"]  # the reader of other programs' files
    for cmd in (["replay", str(path), "--orders", "1", "1", "2"], ["report", str(path), "--output",
                                                                  str(tmp_path / "rep"), "--orders", "1", "1", "2"],
                ["inspect", str(path)], ["identify", str(path), *paths, "--orders", "1", "1", "2", "--online"]):
        rc, err, peak = _child_peak_mb(cmd)
        assert "Traceback" not in err, err
        assert peak < 400, peak  # never the 1 GiB the chunk holds
        assert rc == 0, err  # the samples before the bomb chunk
        if cmd[0] == "replay":
            assert "incomplete" in err and ("declares" in err or "decompresses" in err), err


def test_metadata_orders_are_bounded(tmp_path):
    path = tmp_path / "orders.mcap"
    with Recorder(path, metadata=make_metadata((6000, 6000, 5), {})) as rec:
        for s in range(10):
            rec.write_sample("p", "u", s, s, 0.5)
            rec.write_sample("p", "y", s, s, 0.5)
    rc, err, peak = _child_peak_mb(["replay", str(path)])
    assert rc == 2 and len(err.splitlines()) == 1 and "parameters" in err, err
    assert peak < 400


# ------------------------------------------------------- 6. large messages (bytes)
def test_huge_messages_never_reach_the_service(router, tmp_path, data):
    def attack(cl):
        pu = cl.publisher("wiener/evil/u")
        wait_matching([pu], DEADLINE)
        big = b'{"seq":0,"t":0,"value":0.5' + b" " * (20 << 20) + b"}"
        for _ in range(20):  # 400 MiB in all
            pu.put(big)

    holder = {}

    def extra(st, svc):
        holder["rss"] = svc.peak_rss_mb()

    legit_run(router, tmp_path, data, attack, extra=extra)
    assert holder["rss"] < 600, holder  # 20 messages of 20 MiB: dropped by Zenoh at the link


# --------------------------------------------------------- 7. rotation failure
def test_a_failed_rotation_is_a_write_error_and_drops_no_pair(router, tmp_path, data):
    rec_dir = tmp_path / "rec"
    svc = Service(tmp_path, "--connect", router, "--plant", "legit", "--record", str(rec_dir), "--rotate-s", "1",
                  "--rotate-min-s", "0")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("legit")
        send(pu, py, data, range(N // 2))
        cl.wait_status("legit", lambda s: s["fed"] == N // 2, "the first half")
        shutil.rmtree(rec_dir)  # the next rotation cannot open its file
        st = cl.wait_status("legit", lambda s: s["recording_error"] is not None, "the rotation error")
        assert st["recording"] is None and st["errors"] >= 1
        send(pu, py, data, range(N // 2, N))
        check_legit(cl, data, svc)
    finally:
        cl.close()
        svc.kill()


# ------------------------------------------- 8. SIGTERM under wildcard queries
def test_sigterm_with_many_plants_and_wildcard_queries_in_flight(router, tmp_path, data):
    svc = Service(tmp_path, "--connect", router, "--plant", "*")
    cl = Client(router)
    stop = threading.Event()
    answered = []
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("legit")
        pubs = [(cl.publisher(f"wiener/a{i}/u"), cl.publisher(f"wiener/a{i}/y")) for i in range(300)]
        assert wait_matching([p for pair in pubs for p in pair], DEADLINE)
        for _i, (a, b) in enumerate(pubs):
            a.put(sample_payload(0, 0, 0.5))
            b.put(sample_payload(0, 0, 0.5))
        cl.wait_status("a299", lambda s: s["plants"] >= 300, "300 attacker plants")

        def flood():
            while not stop.is_set():
                try:
                    for _ in cl.session.get("wiener/*/status", timeout=2.0):
                        pass
                except Exception:
                    return

        threads = [threading.Thread(target=flood, daemon=True) for _ in range(4)]
        for t in threads:
            t.start()
        send(pu, py, data, range(N))
        st = cl.wait_status("legit", lambda s: s["fed"] == N, "legit fed under the query flood")
        answered.append(st)
        rc, secs = svc.terminate_timed()
        assert rc == 0 and secs < 5.0, (rc, secs, svc.log())
        assert "FATAL" not in svc.log() and "Traceback" not in svc.log()
    finally:
        stop.set()
        cl.close()
        svc.kill()


# ------------------------------------------------------- 9. one-line exit 2
def _raw_file(path, topics, messages, metadata=None):
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("online_wiener.Sample", "jsonschema", json.dumps(SAMPLE_SCHEMA).encode())
        ids = {t: w.register_channel(t, "json", sid) for t in topics}
        if metadata is not None:
            w.add_metadata("online-wiener", metadata)
        for t, payload, s in messages:
            w.add_message(ids[t], log_time=s, data=payload, publish_time=s)
        w.finish()


def _good_messages(n=300):
    d = generate(paper_system(), n, 0.025, seed=1)
    return [(f"wiener/p/{k}", sample_payload(s, s * 1000, (d.u if k == "u" else d.y)[s]), s)
            for s in range(n) for k in "uy"]


@pytest.mark.parametrize("case", ["seq63", "t63", "nested-sample", "nested-metadata", "resume-since", "start-nan",
                                  "orders-string"])
def test_bad_files_and_arguments_give_one_line_or_a_counted_read(tmp_path, capsys, case):
    path = tmp_path / f"{case}.mcap"
    msgs = _good_messages()
    md = {"orders": "[2, 2, 5]", "options": "{}"}
    args = ["replay", str(path)]
    if case == "seq63":
        msgs.append(("wiener/p/u", b'{"seq":%d,"t":0,"value":1.0}' % (1 << 63), 999))
    elif case == "t63":
        msgs.append(("wiener/p/y", b'{"seq":5000,"t":%d,"value":1.0}' % (1 << 64), 999))
    elif case == "nested-sample":
        msgs.append(("wiener/p/y", b'{"seq":5000,"t":0,"value":' + b"[" * 50000 + b"}", 999))
    elif case == "nested-metadata":
        md["options"] = "[" * 50000
    elif case == "resume-since":
        md["resume"] = json.dumps({"p": {"state": {}, "since": "x"}})
    elif case == "start-nan":
        args += ["--start", "nan"]
    elif case == "orders-string":
        md["orders"] = '"225"'
    _raw_file(path, ["wiener/p/u", "wiener/p/y"], msgs, md)
    rc = cli.main(args)
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    if case in ("seq63", "t63", "nested-sample"):
        assert rc == 0 and "1 invalid" in out.err, out.err  # counted, the rest replayed
    else:
        assert rc == 2 and len(out.err.strip().splitlines()) == 1, out.err


@pytest.mark.parametrize("service, fragment", [
    ('{service: {plant: 5}}', "invalid plant"),
    ('{service: {record: true}}', "record must be"),
    ('{service: {orders: "225"}}', "three integers"),
    ('{service: {queue: 100000000000}}', "queue must be"),
    ('{service: {plant: "**"}}', "several key chunks"),
    ('{service: {plant: "a/b"}}', "invalid plant"),
    ('{service: {}, identifier: ' + "[" * 50000 + "]" * 50000 + "}", "nested"),
])
def test_bad_service_configurations_give_one_line(tmp_path, capsys, service, fragment):
    f = tmp_path / "svc.json5"
    f.write_text(service)
    rc = cli.main(["serve", "--config", str(f), "--connect", "tcp/127.0.0.1:1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and fragment in err and "Traceback" not in err, err


def test_a_huge_queue_on_the_command_line_gives_one_line(capsys):
    rc = cli.main(["serve", "--queue", "100000000000", "--connect", "tcp/127.0.0.1:1"])
    err = capsys.readouterr().err
    assert rc == 2 and "queue must be" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------- 10. plant slots
def test_quiet_plants_are_released_and_the_limit_counts_plants(router, tmp_path, data):
    svc = Service(tmp_path, "--connect", router, "--plant", "*", "--max-plants", "20", "--plant-idle", "5")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pubs = [(cl.publisher(f"wiener/x{i}/u"), cl.publisher(f"wiener/x{i}/y")) for i in range(30)]
        assert wait_matching([p for pair in pubs for p in pair], DEADLINE)
        for _ in range(3):
            for a, _b in pubs:
                a.put(sample_payload(0, 0, 0.5))
        st = cl.wait_status("*", lambda s: s["plants_over_limit"] == 10, "10 plants over the limit")
        assert st["refused"]["messages_over_limit"] == 30 and st["plants"] == 20
        # after 5 s without messages, the 20 attacker plants are released: legit gets a slot
        pu, py = cl.pubs("legit")
        wait_until(lambda: not cl.query("wiener/*/status"), what="the release of the quiet plants")
        send(pu, py, data, range(N))
        def released(st, svc):
            assert st["refused"]["released_idle"] >= 20, st

        check_legit(cl, data, svc, extra=released)
    finally:
        cl.close()
        svc.kill()


# ------------------------------------------------------ 11. --output = input
def test_replay_output_through_a_link_to_the_input_is_refused(tmp_path, capsys):
    path = tmp_path / "run.mcap"
    _raw_file(path, ["wiener/p/u", "wiener/p/y"], _good_messages(), {"orders": "[2, 2, 5]", "options": "{}"})
    before = path.read_bytes()
    link = tmp_path / "link.mcap"
    os.symlink(path, link)
    hard = tmp_path / "hard.mcap"
    os.link(path, hard)
    for out in (link, hard, tmp_path / "." / "run.mcap"):
        rc = cli.main(["replay", str(path), "--output", str(out)])
        err = capsys.readouterr().err
        assert rc == 2 and "same file" in err
    assert path.read_bytes() == before


# ------------------------------------------------------------- 12. smaller
def test_error_lines_stay_short_for_many_plants_long_names_and_headers(tmp_path, capsys):
    path = tmp_path / "many.mcap"
    with Recorder(path, metadata=make_metadata((2, 2, 5), {})) as rec:
        for i in range(3000):
            rec.write_pairs(f"plant-{i:05d}-" + "x" * 100, [0], [0], [0.5], [0], [0.5])
    t0 = time.process_time()
    rc = cli.main(["replay", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and "choose one" in err and len(err) < 2000 and "and 2990 more" in err
    assert time.process_time() - t0 < 30  # linear, not quadratic, in the plants
    # a schema name of 100 kB is not echoed whole
    p2 = tmp_path / "schema.mcap"
    with open(p2, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("S" * 100_000, "protobuf", b"")
        for k in "uy":
            cid = w.register_channel(f"wiener/p/{k}", "protobuf", sid)
            w.add_message(cid, log_time=0, data=b"x", publish_time=0)
        w.finish()
    rc = cli.main(["replay", str(p2)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err) < 600 and "unknown schema" in err
    csv = tmp_path / "wide.csv"
    csv.write_text(",".join(f"col{i}" for i in range(20000)) + "\n1,2\n")
    rc = cli.main(["identify", str(csv), "--orders", "2", "2", "5"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err) < 600 and "missing column" in err


def test_overlapping_patterns_count_each_message_once(router, tmp_path, data):
    svc = Service(tmp_path, "--connect", router, "--plant", "legit", "--plant", "*", "--plant", "leg$*")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("legit")
        send(pu, py, data, range(N))
        def once(st, svc):
            assert st["messages"] == {"u": N, "y": N}, st

        check_legit(cl, data, svc, extra=once)
    finally:
        cl.close()
        svc.kill()


# ------------------------------------------------------ faults: the standby
def test_a_standby_takes_over_a_sigkilled_primary_without_losing_a_sample(router, tmp_path, data):
    (tmp_path / "p").mkdir()
    (tmp_path / "s").mkdir()
    primary = Service(tmp_path / "p", "--connect", router, "--plant", "legit")
    standby = Service(tmp_path / "s", "--connect", router, "--plant", "legit", "--standby")
    cl = Client(router)
    states = []
    try:
        cl.ents.append(cl.session.declare_subscriber("wiener/legit/resume", lambda s: states.append(
            json.loads(s.payload.to_bytes()))))
        cl.subscribe_estimates()
        pu, py = cl.pubs("legit")
        wait_until(lambda: "standby: no output" in standby.log(), what="the standby up")
        cl.wait_status("legit", lambda s: True, "the primary up")  # its subscribers are declared
        send(pu, py, data, range(N // 2))
        cl.wait_status("legit", lambda s: s["fed"] == N // 2, "the primary fed the first half")
        wait_until(lambda: any(st["fed"] == N // 2 for st in states), what="a resume state of the first half")
        replies = cl.query("wiener/legit/status")
        assert len(replies) == 1 and replies[0]["pid"] == primary.proc.pid  # the standby holds no output
        primary.proc.kill()
        primary.proc.wait(timeout=10)
        st = cl.wait_status("legit", lambda s: s["pid"] == standby.proc.pid, "the standby's takeover")
        assert "state of the primary" in standby.log()
        send(pu, py, data, range(N // 2, N))
        st = cl.wait_status("legit", lambda s: s["fed"] == N, "every sample fed by the standby")
        assert st["gaps"] == 0
        want = expected_final(data)
        wait_until(lambda: want in cl.got().get("wiener/legit/estimate", []), what="the uninterrupted final estimate")
        rc, _ = standby.terminate_timed()
        assert rc == 0, standby.log()
    finally:
        cl.close()
        primary.kill()
        standby.kill()
