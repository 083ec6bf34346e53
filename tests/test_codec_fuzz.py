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
from dbc import MessageMonitor, Packer, load_database, message_names

DBC_PATH = Path(dbc.__file__).with_name("btms.dbc")


def _signal_messages(db):
    """The DBC's E2E-protected messages (its UDS/XCP transport frames carry raw bytes: not in the codec)."""
    names = set(message_names())
    return [m for m in db.messages if m.name in names]


@pytest.fixture(scope="module")
def frames():
    """canmatrix frames by ID: the independent decoder."""
    names = set(message_names())          # the transport frames (UDS/XCP) are unknown IDs to the codec
    return {f.arbitration_id.id: f for f in canmatrix.formats.loadp(str(DBC_PATH))[""].frames if f.name in names}


class Oracle:
    """The contract's acceptance rule, written from docs/contract.md, on independent parts
    (crccheck's CRC, canmatrix's decoder, the DBC's min/max and cycle times)."""

    MAX_DELTA = 3

    def __init__(self, frames, receiver):
        self.frames = {i: f for i, f in frames.items()
                       if receiver is None or receiver in f.receivers}
        self.seq: dict[int, dict] = {}

    def reason(self, ident, data, t, extended=False):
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
        data = bytes(data)
        decoded = f.decode(data)
        c = decoded[f"{f.name}_Counter"].raw_value
        timeout = 3 * f.cycle_time / 1000 - 1e-9
        s = self.seq.setdefault(ident, dict(last=None, seen={}, cand=None, resync=None, conflict=None,
                                            ok_t=None, recent={}))
        seen_t = s["recent"].get(data)           # a frame seen within a timeout is no new data
        known = seen_t is not None and t - seen_t < timeout
        s["recent"][data] = t
        after = lambda t0: t0 is None or t - t0 >= timeout          # noqa: E731  (a timeout has passed)
        ahead = lambda c0: c0 is not None and 1 <= (c - c0) % 16 <= self.MAX_DELTA   # noqa: E731

        def head(counter):              # the frames of the MaxDelta counter values behind the head stay
            s["last"] = counter
            s["seen"] = {k: v for k, v in s["seen"].items() if (counter - k) % 16 <= self.MAX_DELTA}
            s["seen"][counter] = data

        if s["conflict"] is not None and not after(s["conflict"]):
            if known:
                return "repeated"
            if c in s["seen"] and s["seen"][c] != data:
                s["conflict"] = t
                return "conflict"
            if c not in s["seen"] and ahead(s["last"]):
                head(c)
            return "held"
        if s["conflict"] is not None:
            s["conflict"] = s["ok_t"] = None
        if after(s["ok_t"]):
            if known:
                return "repeated"
            s["seen"], s["cand"] = {}, None
            reason = "initial"
        elif ahead(s["last"]):
            reason = "ok"
        elif c in s["seen"]:
            if s["seen"][c] == data:
                return "repeated"
            s["conflict"], s["ok_t"], s["cand"] = t, None, None
            return "conflict"
        elif s["cand"] is not None and not after(s["cand"][1]) and ahead(s["cand"][0]):
            if not after(s["resync"]):
                s["conflict"], s["ok_t"], s["cand"] = t, None, None
                return "conflict"
            s["resync"], s["cand"], s["seen"] = t, None, {}
            reason = "resync"
        else:
            s["cand"] = (c, t)
            return "wrong_sequence"
        head(c)
        if any(not (d.signal.min <= d.phys_value <= d.signal.max) for d in decoded.values()):
            return "range"
        s["ok_t"] = t
        return reason


def _feed(monitor, oracle, ident, data, t, extended=False):
    """One frame through both; they must agree.  Returns the reason (None = accepted)."""
    got = monitor.check(ident, data, t, is_extended_id=extended)
    want = oracle.reason(ident, data, t, extended)
    actual = "ok" if got.reason == "ok_some_lost" else got.reason    # the oracle does not count losses
    assert actual == want, (hex(ident), bytes(data).hex(), actual, want)
    assert got.accepted == (want in ("ok", "initial", "resync"))
    return None if got.accepted else actual


def _valid_stream(rng, n):
    """n genuine frames from both nodes, with random in-range values."""
    db = load_database()
    packers = {"PLANT": Packer("PLANT"), "ECU": Packer("ECU")}
    names = [m.name for m in _signal_messages(db)]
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
    repeated = monitor.counts()["repeated"]
    assert accepted == reasons.get(None, 0) and accepted + total_rejects + repeated == n
    # random data almost never passes: CRC failures dominate the known-ID, full-length frames
    assert reasons["crc"] > 0.9 * (reasons["crc"] + reasons.get("wrong_sequence", 0)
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
    for m in _signal_messages(db):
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
    for m in _signal_messages(db):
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
    for m in _signal_messages(db):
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
    IDs, each message on its own DBC cycle: every outcome matches the oracle, no frame with
    one or two flipped bits or a foreign ID is ever accepted, and no genuine frame is
    rejected for its counter (losses are within MaxDelta or re-initialise after a timeout,
    replays are repeats).  CRC-8 J1850 over 80 bits has Hamming distance 3, so a 3-bit error
    can pass (then it must also fit the counter and the ranges): those are counted and
    bounded by the 8-bit check's 1/256."""
    rng = np.random.default_rng(5)
    stream = _valid_stream(rng, 6000)
    genuine = {(f.arbitration_id, f.data) for f in stream}
    ids = sorted(frames)
    cycle_s = {i: f.cycle_time / 1000 for i, f in frames.items()}
    sent = dict.fromkeys(ids, 0)
    monitor, oracle = MessageMonitor(None), Oracle(frames, None)
    counts = {"flip": 0, "drop": 0, "replay": 0, "copy": 0}
    undetected_3bit = genuine_rejected = replays_of_accepted = 0
    accepted_frames = set()
    previous = None
    for f in stream:
        ident, data = f.arbitration_id, bytearray(f.data)
        t = t_own = sent[ident] * cycle_s[ident]        # the sender's own clock
        sent[ident] += 1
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
            (ident, t_prev), data = previous[:2], bytearray(previous[2].data)
            t = t_prev + 1e-4                             # right behind the original
            counts["replay"] += 1
            replays_of_accepted += (ident, bytes(data)) in accepted_frames
        elif u < 0.28:
            ident = int(rng.choice([i for i in ids if i != ident]))
            counts["copy"] += 1
        r = _feed(monitor, oracle, ident, bytes(data), t)
        if r is None and (ident, bytes(data)) not in genuine:
            assert flips == 3, (hex(ident), bytes(data).hex(), flips)
            undetected_3bit += 1
        if bytes(data) == f.data and ident == f.arbitration_id and r is not None:
            genuine_rejected += 1
        if r is None:
            accepted_frames.add((ident, bytes(data)))
        previous = (f.arbitration_id, t_own, f)        # not t: a replay's time is another message's clock
    assert min(counts.values()) > 100
    assert undetected_3bit <= stats.binom.ppf(1 - 1e-6, counts["flip"] // 3 + 1, 1 / 256)
    rejects = {r: sum(monitor.rejects(n)[r] for n in monitor.message_names)
               for r in ("crc", "wrong_sequence", "conflict", "range", "dlc")}
    assert rejects["crc"] > 0 and rejects["dlc"] == 0
    # a forged frame that slipped through the CRC can cost the next genuine one or two frames
    assert genuine_rejected <= 2 * undetected_3bit, (genuine_rejected, undetected_3bit, rejects)
    c = monitor.counts()
    # a replay of a frame already accepted is a repeat (not an error), every one of them
    assert c["repeated"] == replays_of_accepted > 100 and c["lost"] > 0


def test_strict_counter_baseline_rejects_what_the_tolerance_accepts():
    """The same lossy stream through MaxDelta = 1 (the old rule: exactly +1) rejects good
    frames after every loss; the default window rejects none (it must differ)."""
    rng = np.random.default_rng(11)
    packer = Packer("PLANT")
    frames_ = [packer.pack("PLANT_MEASUREMENTS", ModuleTemp=25.0 + 0.01 * k, InletAirTemp=25.0, CellCurrent=1.0)
               for k in range(3000)]
    kept = [(k * 0.1, f) for k, f in enumerate(frames_) if rng.random() >= 0.2]
    strict, tolerant = MessageMonitor("ECU", max_delta=1), MessageMonitor("ECU")
    for t, f in kept:
        strict.update(f.arbitration_id, f.data, t)
        tolerant.update(f.arbitration_id, f.data, t)
    assert tolerant.reject_total() == 0 and tolerant.accepted("PLANT_MEASUREMENTS") == len(kept)
    assert strict.rejects("PLANT_MEASUREMENTS")["wrong_sequence"] > 0.1 * len(kept)


# ------------------------------------------------------------------ the compiled packer

def _reference_bytes(db, name: str, signals: dict, counter: int) -> bytes:
    """cantools' own encoder with crccheck's CRC: what the compiled packer must give."""
    msg = db.get_message_by_name(name)
    data = bytearray(msg.encode(dict(signals, **{f"{name}_Counter": counter, f"{name}_CRC": 0}),
                                scaling=True, padding=False, strict=True))
    data[7] = Crc8SaeJ1850.calc(bytes([msg.frame_id & 0xFF, msg.frame_id >> 8]) + data[:7])
    return bytes(data)


@pytest.mark.parametrize("sender", ["PLANT", "ECU"])
def test_compiled_packer_gives_cantools_bytes_over_every_signal_range(sender):
    """Random physical values over each signal's whole DBC range (its ends and values on and between
    the scale's steps, where rounding differs), a rolling counter over two wraps: byte-identical
    to cantools + J1850 for every message, counter and CRC included."""
    db = load_database()
    rng = np.random.default_rng(17)
    packer = Packer(sender, db)
    for name in packer.message_names:
        msg = db.get_message_by_name(name)
        data_sigs = [s for s in msg.signals if not s.name.endswith(("_Counter", "_CRC"))]
        for i in range(400):
            values = {}
            for s in data_sigs:
                lo, hi = float(s.minimum), float(s.maximum)
                pick = i % 4
                if pick == 0:
                    v = float(rng.choice([lo, hi]))
                elif pick == 1:      # exactly on a step of the scale
                    v = s.offset + s.scale * float(rng.integers(round((lo - s.offset) / s.scale),
                                                                round((hi - s.offset) / s.scale) + 1))
                    v = min(max(v, lo), hi)
                elif pick == 2:      # half-way between two steps: the rounding rule decides
                    v = min(max(s.offset + s.scale * (float(rng.integers(-1000, 1000)) + 0.5), lo), hi)
                else:
                    v = float(rng.uniform(lo, hi))
                values[s.name] = int(v) if s.scale == 1 and s.offset == 0 and pick != 3 else v
            counter = i % 16
            got = packer.pack(name, **values).data
            assert got == _reference_bytes(db, name, values, counter), (name, values, counter)
            order = packer.data_signals(name)
            assert packer.pack_values(name, [values[n] for n in order], counter=counter) == got


def test_compiled_packer_accepts_named_values_bools_and_numpy_like_pack_did():
    db = load_database()
    packer = Packer("ECU", db)
    sig = dict(FanVelocityCmd=np.float64(7.25), TemperingPowerCmd=np.float32(10.5), ControllerMode="NMPC",
               ControlStep=np.int64(65535))
    ref = dict(sig, FanVelocityCmd=7.25, TemperingPowerCmd=10.5, ControllerMode=4, ControlStep=65535)
    assert packer.pack("ECU_FAN_COMMAND", **sig).data == _reference_bytes(db, "ECU_FAN_COMMAND", ref, 0)
    plant = Packer("PLANT", db)
    st = dict(PlantTime=1.5, FanVelocityApplied=0.0, SafeFanActive=True, CmdTimeoutActive=False)
    assert plant.pack("PLANT_STATUS", **st).data == _reference_bytes(
        db, "PLANT_STATUS", dict(st, SafeFanActive=1, CmdTimeoutActive=0), 0)
    with pytest.raises(dbc.CodecError, match="outside its DBC range"):
        plant.pack_values("PLANT_STATUS", [1.5, 150.01, 0, 0])
    with pytest.raises(dbc.CodecError, match="4 signals"):
        plant.pack_values("PLANT_STATUS", [1.5, 0.0, 0])
