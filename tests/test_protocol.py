import json
import random
import subprocess

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from isptrack import protocol as P
from tests.conftest import tool

INFO = P.Info(3, "ISP0042", 1, 2, 1000, *P.REFERENCE_LSB)


def sample_frame(seq, dev=3, t=None):
    return P.encode_sample(dev, seq, seq * 1000 if t is None else t, (0, 0, 1000), (1, -2, 3), (100, 200, -300))


def test_crc_check_value():
    assert P.crc16(b"123456789") == 0x29B1


def test_roundtrip_info_and_sample_in_si_units():
    d = P.BinaryDecoder()
    out = d.feed(P.encode_info(INFO) + sample_frame(7))
    assert out.infos[0].serial == "ISP0042" and out.infos[0].rate_hz == 1000
    s = out.samples
    assert len(s) == 1 and s.dev[0] == 3 and s.seq[0] == 7 and s.t_us[0] == 7000
    np.testing.assert_allclose(s.acc[0], [0, 0, 9.80665], rtol=1e-6)
    np.testing.assert_allclose(s.gyr[0], [1e-3, -2e-3, 3e-3], rtol=1e-6)
    np.testing.assert_allclose(s.mag[0], [10, 20, -30], rtol=1e-6)


def test_samples_before_info_are_dropped_and_counted():
    d = P.BinaryDecoder()
    out = d.feed(sample_frame(0) + sample_frame(1))
    assert len(out.samples) == 0 and d.counters.dropped_no_info == 2
    out = d.feed(P.encode_info(INFO) + sample_frame(2))
    assert len(out.samples) == 1


def test_operator_sensitivities_replace_info():
    d = P.BinaryDecoder({3: (1.0, 1.0, 1.0)})
    out = d.feed(sample_frame(0))
    assert out.samples.acc[0, 2] == 1000.0


def test_byte_by_byte_feed():
    data = P.encode_info(INFO) + b"".join(sample_frame(i) for i in range(20))
    d = P.BinaryDecoder()
    n = sum(len(d.feed(data[i:i + 1]).samples) for i in range(len(data)))
    assert n == 20 and d.counters.bytes_discarded == 0


def test_seq_gaps_wrap_and_restart():
    d = P.BinaryDecoder()
    d.feed(P.encode_info(INFO))
    out = d.feed(sample_frame(65534, t=1000) + sample_frame(65535, t=2000) + sample_frame(0, t=3000)
                 + sample_frame(3, t=6000))
    assert len(out.samples) == 4
    assert d.counters.seq_gaps == 1 and d.counters.lost_samples == 2 and d.counters.restarts == 0
    out = d.feed(sample_frame(4, t=10))          # time went backwards: restarted
    assert d.counters.restarts == 1 and out.samples.restart[0]
    out = d.feed(P.encode_info(P.Info(3, "OTHER", 1, 2, 1000, *P.REFERENCE_LSB)))
    assert d.counters.restarts == 2 and out.restarts == [3]


def test_false_sync_inside_payload_and_garbage():
    # payload bytes that look like SYNC, garbage with a false SYNC and a huge LEN before a real frame
    s = P.encode_sample(3, 0xA55A, 0x5AA5A55A, (0xA5, 0x5A, 0), (0, 0, 0), (0, 0, 0))
    data = P.encode_info(INFO) + b"\xa5\x5a\xfa\x01\x02" + s + b"\xa5" + sample_frame(1) + b"\x00\xa5\x5a"
    d = P.BinaryDecoder()
    out = d.feed(data)
    assert len(out.samples) == 2 and out.samples.seq.tolist() == [0xA55A, 1]


def test_unknown_type_counted():
    d = P.BinaryDecoder()
    d.feed(P.encode_frame(b"\x7f hello") + P.encode_info(INFO) + sample_frame(0))
    assert d.counters.unknown_types == 1 and d.counters.samples == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_arbitrary_bytes_never_raise_nor_yield_bad_frames(data):
    d = P.BinaryDecoder({d: P.REFERENCE_LSB for d in range(256)})
    out = d.feed(data)
    c = d.counters
    assert c.frames + c.crc_errors + c.bad_length >= c.samples
    # every delivered sample must re-encode to a frame that occurs in the input
    for k in range(len(out.samples)):
        s = out.samples
        counts = np.rint(np.concatenate([s.acc[k] / P.REFERENCE_LSB[0], s.gyr[k] / P.REFERENCE_LSB[1],
                                         s.mag[k] / P.REFERENCE_LSB[2]])).astype(int)
        frame = P.encode_sample(int(s.dev[k]), int(s.seq[k]), int(s.t_us[k]), counts[:3], counts[3:6], counts[6:])
        assert frame in data


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.binary(max_size=40), st.integers(0, 5)), min_size=1, max_size=40),
       st.randoms(use_true_random=False))
def test_intact_frames_recovered_among_damage(items, rnd):
    """Valid frames interleaved with garbage, truncated frames and bit-flipped frames: every intact frame
    comes out, in order, and nothing else."""
    stream = bytearray(P.encode_info(INFO))
    expect = []
    for seq, (intact, garbage, damage) in enumerate(items):
        stream += garbage
        f = bytearray(sample_frame(seq))
        if intact:
            expect.append(seq)
        elif damage <= 2:     # truncation
            f = f[:rnd.randint(1, len(f) - 1)]
        else:                 # a bit flip
            i = rnd.randrange(len(f))
            f[i] ^= 1 << rnd.randrange(8)
        stream += f
    d = P.BinaryDecoder()
    got = []
    pos = 0
    while pos < len(stream):
        n = rnd.randint(1, 64)
        got += d.feed(bytes(stream[pos:pos + n])).samples.seq.tolist()
        pos += n
    # a damaged frame can only be "recovered" if the damage happened to leave a valid frame behind
    assert [s for s in got if s in expect] == expect
    assert set(got) <= set(range(len(items)))


def test_a_long_run_of_samples_decodes_in_one_feed():
    data = P.encode_info(INFO) + P.encode_samples(3, np.arange(5000), np.arange(5000) * 1000,
                                                   np.zeros((5000, 9), dtype=int))
    d = P.BinaryDecoder()
    assert len(d.feed(data).samples) == 5000


def test_ascii_variant():
    good = P.encode_ascii(2, 5, 123, (0, 0, 9.81), (0.1, 0, 0), (20, 0, -40))
    bad_cs = good.replace(b"*", b"*0").replace(b"\r", b"")[:-3] + b"00\r\n"
    few = b"$ISP,1,2,3*" + f"{0:02X}".encode() + b"\r\n"
    long = b"$" + b"9" * 300 + b"\r\n"
    d = P.AsciiDecoder()
    out = d.feed(good + bad_cs + few + long + P.encode_ascii(2, 6, 133, (0, 0, 9.81), (0, 0, 0), (20, 0, -40)))
    assert out.samples.seq.tolist() == [5, 6]
    np.testing.assert_allclose(out.samples.mag[0], [20, 0, -40])
    assert d.counters.crc_errors >= 1 and d.counters.malformed >= 2


def test_decode_cli(tmp_path):
    rng = random.Random(1)
    data = bytearray(P.encode_info(INFO))
    for i in range(50):
        f = bytearray(sample_frame(i))
        if i % 10 == 5:
            f[10] ^= 0x10
        data += f + bytes(rng.randrange(256) for _ in range(rng.randrange(3)))
    cap = tmp_path / "cap.bin"
    cap.write_bytes(bytes(data))
    r = subprocess.run([tool("isptrack"), "decode", str(cap)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert lines[0]["type"] == "info" and lines[-1]["type"] == "counters"
    samples = [x for x in lines if x["type"] == "sample"]
    assert len(samples) == 45 and lines[-1]["crc_errors"] >= 5


def _feed_all(d, stream, cuts):
    """Feed stream in the chunks cuts gives; everything that came out, field by field, and the counters."""
    out = {f: [] for f in ("dev", "seq", "t_us", "restart", "acc", "gyr", "mag")}
    restarts, infos, pos = [], [], 0
    for n in cuts + [len(stream)]:
        r = d.feed(bytes(stream[pos:pos + n]))
        pos += n
        # what the reader skips looking at when the decoder says so ("True: maybe") must hold
        assert r.any_restart or not r.samples.restart.any()
        assert r.several_devices or len(set(r.samples.dev.tolist())) <= 1
        for f in out:
            out[f].append(getattr(r.samples, f))
        restarts += r.restarts
        infos += [(i.dev, i.serial, i.sensitivities()) for i in r.infos]
    return {f: np.concatenate(v) for f, v in out.items()}, restarts, infos, d.counters.as_dict()


def _damaged_stream(items, rnd, runs=1, announce=False):
    """Three devices (one never announced) with seq gaps, duplicates, restarts, swapped packs, other
    sensitivities, garbage, truncation, bit flips and other message types; each sample item repeated
    ``runs`` times (runs of intact frames, with their gaps and duplicates inside); ``announce``: the two
    announced devices' INFO first."""
    stream = bytearray()
    if announce:
        for dev in (3, 4):
            stream += P.encode_info(P.Info(dev, "ISP0", 1, 2, 1000, *P.REFERENCE_LSB))
    seq = {3: 0, 4: 100, 9: 7}
    for kind, devi, garbage, x in items:
        dev = (3, 4, 9)[devi]
        if kind == 0:       # an INFO: the same pack, another serial (a swap), or other sensitivities
            lsb = P.REFERENCE_LSB if x % 3 else (0.002, 0.001, 0.2)
            stream += P.encode_info(P.Info(dev, f"ISP{x % 2}", 1, 2, 1000, *lsb)) if dev != 9 else b""
            continue
        if kind == 1:
            stream += garbage
        if kind == 2:       # another message type
            stream += P.encode_frame(bytes([0x07]) + garbage)
            continue
        for r in range(runs if kind != 1 else 1):
            if kind == 3:
                seq[dev] += x   # a gap (or a restart, once it wraps the comparison)
            if kind != 4:       # 4: a duplicate of the last
                seq[dev] += 1
            if kind == 5:
                seq[dev] -= 2 * x   # back in time: a restart
            f = bytearray(P.encode_sample(dev, seq[dev] & 0xFFFF, (seq[dev] * 1000) & 0xFFFFFFFF,
                                          (x, -x, 1000 + r), (1, -2, 3 * x), (100, 200, -300)))
            if kind == 6:
                f = f[:rnd.randint(1, len(f) - 1)]
            elif kind == 7:
                i = rnd.randrange(len(f))
                f[i] ^= 1 << rnd.randrange(8)
            stream += f
    return stream


def _same(got, ref):
    for f in ref[0]:
        assert got[0][f].dtype == ref[0][f].dtype, f
        np.testing.assert_array_equal(got[0][f], ref[0][f], err_msg=f)
    assert got[1:] == ref[1:]


_ITEMS = st.lists(st.tuples(st.integers(0, 9), st.integers(0, 2), st.binary(max_size=12), st.integers(0, 30)),
                  min_size=1, max_size=80)


@settings(max_examples=300, deadline=None)
@given(_ITEMS, st.lists(st.integers(1, 400), max_size=30), st.randoms(use_true_random=False), st.booleans(),
       st.integers(1, 12), st.booleans())
def test_the_numpy_scans_fast_path_decodes_exactly_as_its_loop(items, cuts, rnd, fixed, runs, announce):
    """The numpy scan's run of intact samples taken at once (BinaryDecoder fast) against its frame-by-frame
    loop, on damaged streams with runs of samples, fed in the same chunks: every sample, restart, INFO and
    counter the same."""
    stream = _damaged_stream(items, rnd, runs, announce)
    sens = {3: P.REFERENCE_LSB} if fixed else None
    _same(_feed_all(P.BinaryDecoder(sens, compiled=False, fast=True), stream, cuts),
          _feed_all(P.BinaryDecoder(sens, compiled=False, fast=False), stream, cuts))


@settings(max_examples=200, deadline=None)
@given(_ITEMS, st.lists(st.integers(1, 90), max_size=30), st.randoms(use_true_random=False), st.booleans())
def test_the_compiled_scan_decodes_exactly_as_the_python_scan(items, cuts, rnd, fixed):
    """The damaged streams (_damaged_stream) fed in the same chunks to the compiled scan
    (isptrack.kernels.isp_scan) and to the Python reference: every sample, restart, INFO and counter the
    same."""
    from isptrack import kernels
    if not kernels.ENABLED:
        import pytest
        pytest.skip(f"no compiled kernels: {kernels.REASON}")
    stream = _damaged_stream(items, rnd)
    sens = {3: P.REFERENCE_LSB} if fixed else None
    _same(_feed_all(P.BinaryDecoder(sens, compiled=True), stream, cuts),
          _feed_all(P.BinaryDecoder(sens, compiled=False), stream, cuts))
