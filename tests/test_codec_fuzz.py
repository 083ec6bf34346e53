"""Fuzzing the receive path: random and mutated frames never raise, and a frame is
accepted exactly when an independent oracle (crccheck's CRC, canmatrix's decoder
and the DBC's min/max, with the contract's counter rule) says it is valid."""
from __future__ import annotations

from pathlib import Path

import canmatrix.formats
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850
from scipy import stats

import dbc
from dbc import MessageMonitor, Packer, load_database

DBC_PATH = Path(dbc.__file__).with_name("btms.dbc")


@pytest.fixture(scope="module")
def frames():
    """canmatrix frames by ID: the independent decoder."""
    return {f.arbitration_id.id: f for f in canmatrix.formats.loadp(str(DBC_PATH))[""].frames}


class Oracle:
    """The contract's acceptance rule, written from the DBC comment, on independent parts."""

    def __init__(self, frames, receiver):
        self.frames = {i: f for i, f in frames.items()
                       if receiver is None or receiver in f.receivers}
        self.last_counter: dict[int, int] = {}

    def reason(self, ident, data, extended=False):
        f = None if extended else self.frames.get(ident)
        if f is None:
            return "unknown_id"
        if len(data) != f.size:
            return "dlc"
        crc_sig = next(s for s in f.signals if s.name == f"{f.name}_CRC")
        crc_byte = crc_sig.start_bit // 8
        protected = bytes([ident & 0xFF, ident >> 8]) + data[:crc_byte] + data[crc_byte + 1:]
        if data[crc_byte] != Crc8SaeJ1850.calc(protected):
            return "crc"
        decoded = f.decode(bytes(data))
        counter = decoded[f"{f.name}_Counter"].raw_value
        previous, self.last_counter[ident] = self.last_counter.get(ident), counter
        if previous is not None and counter != (previous + 1) % 16:
            return "counter"
        if any(not (d.signal.min <= d.phys_value <= d.signal.max) for d in decoded.values()):
            return "range"
        return None


def _feed(monitor, oracle, ident, data, t, extended=False):
    """One frame through both; they must agree.  Returns the reason (None = accepted)."""
    got = monitor.update(ident, data, t, is_extended_id=extended)
    want = oracle.reason(ident, data, extended)
    actual = None if got is not None else monitor.last_reject[1]
    assert actual == want, (hex(ident), bytes(data).hex(), actual, want)
    return actual


def _valid_stream(rng, n):
    """n genuine frames from both nodes, with random in-range values."""
    db = load_database()
    packers = {"PLANT": Packer("PLANT"), "ECU": Packer("ECU")}
    names = [m.name for m in db.messages]
    out = []
    for _ in range(n):
        m = db.get_message_by_name(names[rng.integers(len(names))])
        values = {}
        for s in m.signals:
            if s.name.endswith(("_Counter", "_CRC")):
                continue
            if s.choices:
                values[s.name] = int(rng.choice(list(s.choices)))
            else:
                values[s.name] = float(rng.uniform(s.minimum, s.maximum))
        out.append(packers[m.senders[0]].pack(m.name, **values))
    return out


@pytest.mark.parametrize("receiver", [None, "ECU", "PLANT"])
def test_random_frames_any_id_any_dlc(frames, receiver):
    rng = np.random.default_rng(20170101)
    monitor, oracle = MessageMonitor(receiver), Oracle(frames, receiver)
    known = np.array(sorted(frames))
    n = 8000
    reasons: dict = {}
    for k in range(n):
        ident = int(rng.choice(known)) if rng.random() < 0.6 else int(rng.integers(0, 0x800))
        dlc = 8 if rng.random() < 0.8 else int(rng.integers(0, 13))
        data = rng.integers(0, 256, dlc, dtype=np.uint8).tobytes()
        extended = bool(rng.random() < 0.03)
        r = _feed(monitor, oracle, ident, data, k * 1e-3, extended)
        reasons[r] = reasons.get(r, 0) + 1
    assert sum(reasons.values()) == n
    total_rejects = monitor.reject_total() + monitor.unknown_id_count
    accepted = sum(monitor.accepted(name) for name in monitor.message_names)
    assert accepted == reasons.get(None, 0) and accepted + total_rejects == n
    # random data almost never passes: CRC failures dominate the known-ID, full-length frames
    assert reasons["crc"] > 0.9 * (reasons["crc"] + reasons.get("counter", 0)
                                   + reasons.get("range", 0) + reasons.get(None, 0))
    assert reasons["unknown_id"] > 0 and reasons["dlc"] > 0


def test_random_payload_passes_crc_at_the_rate_of_an_8_bit_check(frames):
    """With CRC-8 a random payload matches with p = 1/256; the observed count must be
    inside the binomial 1 - 1e-6 interval (the counter and range then reject most)."""
    rng = np.random.default_rng(42)
    monitor, oracle = MessageMonitor(None), Oracle(frames, None)
    ids = sorted(frames)
    per_id = 6000
    passed_crc = accepted = 0
    for ident in ids:
        for k in range(per_id):
            data = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
            r = _feed(monitor, oracle, ident, data, k * 1e-3)
            passed_crc += r != "crc"
            accepted += r is None
    n = per_id * len(ids)
    lo, hi = stats.binom.interval(1 - 1e-6, n, 1 / 256)
    assert lo <= passed_crc <= hi, (passed_crc, n / 256)
    assert accepted <= passed_crc


def test_every_single_and_double_bit_flip_is_rejected():
    db = load_database()
    for m in db.messages:
        packer = Packer(m.senders[0])
        values = {s.name: (min(s.choices) if s.choices else s.maximum / 3) for s in m.signals
                  if not s.name.endswith(("_Counter", "_CRC"))}
        f0, f1 = packer.pack(m.name, **values), packer.pack(m.name, **values)
        monitor = MessageMonitor(None)
        assert monitor.update(f0.arbitration_id, f0.data, 0.0) is not None
        word = int.from_bytes(f1.data, "little")
        patterns = [1 << i for i in range(64)]
        patterns += [(1 << i) | (1 << j) for i in range(64) for j in range(i + 1, 64)]
        for e in patterns:
            data = (word ^ e).to_bytes(8, "little")
            assert monitor.update(f1.arbitration_id, data, 0.05) is None, (m.name, hex(e))
            assert monitor.last_reject == (m.name, "crc")
        assert monitor.rejects(m.name)["crc"] == 64 + 64 * 63 // 2
        assert monitor.latest(m.name) == db.decode_message(m.frame_id, f0.data, decode_choices=False)
        # the untouched frame is still in sequence: the flips never moved the counter state
        assert monitor.update(f1.arbitration_id, f1.data, 0.1) is not None


def test_every_burst_error_up_to_8_bits_is_rejected():
    """A CRC of degree 8 detects every burst of length <= 8 in its bit order
    (bytes in order, most significant bit first)."""
    db = load_database()
    for m in db.messages:
        packer = Packer(m.senders[0])
        values = {s.name: (min(s.choices) if s.choices else s.minimum) for s in m.signals
                  if not s.name.endswith(("_Counter", "_CRC"))}
        f = packer.pack(m.name, **values)
        word = int.from_bytes(f.data, "big")
        monitor = MessageMonitor(None)
        tried = 0
        for length in range(1, 9):
            inner = range(2 ** (length - 2)) if length >= 2 else [0]
            for middle in inner:
                burst = 1 if length == 1 else 1 | (middle << 1) | (1 << (length - 1))
                for shift in range(64 - length + 1):
                    data = (word ^ (burst << shift)).to_bytes(8, "big")
                    assert monitor.update(f.arbitration_id, data, 0.0) is None
                    tried += 1
        assert monitor.rejects(m.name)["crc"] == tried == 7423
        assert monitor.update(f.arbitration_id, f.data, 0.0) is not None


def test_frame_copied_to_any_other_id_fails_crc():
    db = load_database()
    genuine = {}
    for m in db.messages:
        values = {s.name: (min(s.choices) if s.choices else s.maximum / 2) for s in m.signals
                  if not s.name.endswith(("_Counter", "_CRC"))}
        genuine[m.frame_id] = Packer(m.senders[0]).pack(m.name, **values)
    for src, f in genuine.items():
        for dst in genuine:
            if dst == src:
                continue
            monitor = MessageMonitor(None)
            assert monitor.update(dst, f.data, 0.0) is None
            assert monitor.last_reject == (db.get_message_by_frame_id(dst).name, "crc")


def test_mutated_valid_stream_matches_the_oracle(frames):
    """Genuine traffic with bit flips, lost frames, replays and frames copied to other
    IDs: every outcome matches the oracle, and no frame with one or two flipped bits or
    a foreign ID is ever accepted.  CRC-8 J1850 over 80 bits has Hamming distance 3, so
    a 3-bit error can pass (then it must also fit the counter and the ranges): those
    are counted and bounded by the 8-bit check's 1/256."""
    rng = np.random.default_rng(5)
    stream = _valid_stream(rng, 6000)
    genuine = {(f.arbitration_id, f.data) for f in stream}
    ids = sorted(frames)
    monitor, oracle = MessageMonitor(None), Oracle(frames, None)
    counts = {"flip": 0, "drop": 0, "replay": 0, "copy": 0}
    undetected_3bit = 0
    previous = None
    for k, f in enumerate(stream):
        ident, data = f.arbitration_id, bytearray(f.data)
        flips = 0
        u = rng.random()
        if u < 0.15:
            flips = int(rng.integers(1, 4))
            for bit in rng.choice(64, size=flips, replace=False):
                data[bit // 8] ^= 1 << (bit % 8)
            counts["flip"] += 1
        elif u < 0.20:
            counts["drop"] += 1
            continue
        elif u < 0.25 and previous is not None:
            ident, data = previous.arbitration_id, bytearray(previous.data)
            counts["replay"] += 1
        elif u < 0.28:
            ident = int(rng.choice([i for i in ids if i != ident]))
            counts["copy"] += 1
        r = _feed(monitor, oracle, ident, bytes(data), k * 1e-3)
        if r is None and (ident, bytes(data)) not in genuine:
            assert flips == 3, (hex(ident), bytes(data).hex(), flips)
            undetected_3bit += 1
        previous = f
    assert min(counts.values()) > 100
    assert undetected_3bit <= stats.binom.ppf(1 - 1e-6, counts["flip"] // 3 + 1, 1 / 256)
    rejects = {r: sum(monitor.rejects(n)[r] for n in monitor.message_names)
               for r in ("crc", "counter", "range", "dlc")}
    assert rejects["crc"] > 0 and rejects["counter"] > 0 and rejects["dlc"] == 0
