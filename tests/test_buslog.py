"""Bus logs by suffix (dbc.buslog) and btms export-mdf, from the frames of a real rig run.

A short in-process HIL run (plant and ECU nodes on python-can's virtual bus, recorded
as candump by the rig) supplies the frames; each format is written by
open_bus_logger and read back with python-can's LogReader (and asammdf for MF4).
"""
from __future__ import annotations

import re
import subprocess
import sys

import can
import cantools
import numpy as np
import pytest
from _shared import budget, scaled_realtime_factor

from btms_schema import ConfigError
from dbc.buslog import FORMATS, check_bus_log_path, export_mdf, open_bus_logger
from dbc.codec import DEFAULT_DBC_PATH, check_log

SCENARIO = """\
name: buslog
platform: phev
cycle: udds
duration_s: 20
plant: {model: high_fidelity, initial_temp_c: 34.5, initial_soc: 0.85, step_s: 0.01}
controller: {type: rule_based, v_max_mps: 24.0}
rig: {interface: socketcan, channel: vcan0, realtime_factor: RTF}
"""

#: the channel each format reads back for a frame written on 'vcan0' (the binary and
#: vendor formats store a bus number: python-can takes the trailing digits; TRC's buses
#: count from 1)
CHANNEL_BACK = {".log": "vcan0", ".asc": 0, ".blf": 0, ".trc": 1, ".mf4": 0, ".db": None}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("buslog")
    rtf = scaled_realtime_factor(20.0)          # 20x on the idle reference host, slower on a busier one
    (d / "buslog.yaml").write_text(SCENARIO.replace("RTF", str(rtf)))
    out = d / "run"
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "hil", str(d / "buslog.yaml"), "--in-process",
                        "--out", str(out)], capture_output=True, text=True, timeout=budget(300))
    assert r.returncode in (0, 4), r.stderr[-2000:]      # 4: complete but INVALID (a loaded host): the log is whole
    frames = list(can.LogReader(str(out / "bus.log")))
    assert len(frames) > 500
    return out, frames, rtf


def _asammdf():
    """asammdf through the project's own switch (btms_schema.lazy_mdf hides it from python-can's
    first import; dbc.buslog enables it for a .mf4): pytest.importorskip met that hidden entry and
    skipped these three tests in every host suite run whose worker imported btms_schema before
    python-can, although asammdf is installed. Skipped only where it is not installed."""
    from btms_schema.lazy_mdf import enable_mf4

    if not enable_mf4():
        pytest.skip("asammdf is not installed (pip install 'btms-hil[mdf]')")
    import asammdf

    return asammdf


def _needs(suffix):
    if suffix == ".mf4":
        _asammdf()


@pytest.mark.parametrize("suffix", list(FORMATS))
def test_each_format_round_trips_the_frames(run, tmp_path, suffix):
    _needs(suffix)
    _, frames, _ = run
    assert frames[0].channel == "vcan0"      # the in-process bus carries the scenario's channel name
    path = tmp_path / f"bus{suffix}"
    with open_bus_logger(path, "vcan0") as log:
        for msg in frames:
            log.on_message_received(msg)
    back = list(can.LogReader(str(path)))
    assert len(back) == len(frames)
    for a, b in zip(frames, back):
        assert (b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame, b.dlc) == \
               (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.dlc)
        assert bytes(b.data) == bytes(a.data)
        assert b.channel == CHANNEL_BACK[suffix]
    t_src = np.array([m.timestamp for m in frames])
    t_back = np.array([m.timestamp for m in back])
    if suffix == ".asc":
        # ASC stores times relative to a start whose header clock has 1 ms resolution
        # (python-can reads it relative by default): the offsets must agree to 1 us
        t_back_abs = np.array([m.timestamp for m in can.ASCReader(str(path), relative_timestamp=False)])
        # (the absolute start read back from the header was seen 98 ms off once the in-process bus
        # carried vcan0; the header's date is python-can's, the offsets below are ours)
        assert np.ptp(t_back_abs - t_src) < 1e-6 and np.abs(t_back_abs - t_src).max() < 1.0
        t_src = t_src - t_src[0]
    err = np.abs(t_back - t_src).max()
    print(f"{suffix}: {len(back)} frames, max |dt| = {err:.3g} s")
    assert err < 1e-6
    # the rig's own report check (hil.write_report) reads every format like the candump log
    src, got = check_log(run[0] / "bus.log", realtime_factor=run[2]), check_log(path, realtime_factor=run[2])
    assert got.frames == src.frames and got.ok == src.ok and got.problems() == src.problems()


def test_asc_keeps_a_frame_stamped_before_the_first_on_the_logs_time_base(tmp_path):
    """A node's log gets frames out of time order (its send stamped at the send, then a frame its
    socket received just before): in ASC every frame reads back on one time base, one earlier than
    the log's first at the start (python-can's ASC writer put it on the epoch base: a plant.asc
    read back once spanned 1.8e9 s), the later ones at their offsets."""
    t0 = 1_797_000_000.0                                     # a wall-clock time stamp (Dec 2026)
    stamps = [t0, t0 - 0.002, t0 + 0.25, t0 + 0.5]
    path = tmp_path / "node.asc"
    with open_bus_logger(path, "vcan0") as log:
        for k, t in enumerate(stamps):
            log.on_message_received(can.Message(timestamp=t, arbitration_id=0x100 + k, data=[k] * 8,
                                                is_extended_id=False, channel="vcan0"))
    assert log.frames == 4 and log.early_frames == 1
    back = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in back] == [0x100, 0x101, 0x102, 0x103]
    got = np.array([m.timestamp for m in back])
    np.testing.assert_allclose(got - got[0], [0.0, 0.0, 0.25, 0.5], atol=1e-6)


def test_mf4_needs_the_channel_stamp(run, tmp_path):
    """Baseline of the channel stamp: the in-process bus name written as is does not fit
    MF4's bus-channel byte once its trailing digits exceed 255 (the issue's OverflowError)."""
    _asammdf()
    _, frames, _ = run
    msg = can.Message(timestamp=frames[0].timestamp, arbitration_id=frames[0].arbitration_id,
                      data=frames[0].data, is_extended_id=False, channel="btms-hil-6349-820d6900")
    with pytest.raises(OverflowError):
        with open_bus_logger(tmp_path / "raw.mf4", channel=None) as log:
            log.on_message_received(msg)
    with open_bus_logger(tmp_path / "stamped.mf4", channel="vcan0") as log:
        log.on_message_received(msg)
    (back,) = list(can.LogReader(str(tmp_path / "stamped.mf4")))
    assert bytes(back.data) == bytes(msg.data) and back.channel == 0


def test_export_mdf_decodes_every_signal_with_its_unit(run, tmp_path):
    asammdf = _asammdf()
    out_dir, frames, _ = run
    res = export_mdf(out_dir, tmp_path / "signals.mf4")
    assert res["frames"] == len(frames)
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    mdf = asammdf.MDF(str(tmp_path / "signals.mf4"))
    start = mdf.header.start_time.timestamp()
    checked = 0
    for message in db.messages:
        ours = [m for m in frames if m.arbitration_id == message.frame_id]
        if not ours:
            continue
        # independent decode of the same frames with cantools
        ref = [message.decode(bytes(m.data), decode_choices=False) for m in ours]
        for sig in message.signals:
            got = mdf.get(sig.name, raw=bool(sig.choices))      # value tables: compare the numbers
            assert (got.unit or "") == (sig.unit or ""), sig.name
            assert len(got.samples) == len(ours), sig.name
            assert np.allclose(got.samples.astype(float), [r[sig.name] for r in ref], rtol=0, atol=1e-9)
            assert np.abs(start + got.timestamps - np.array([m.timestamp for m in ours])).max() < 1e-6
            checked += 1
    mdf.close()
    assert checked == res["signals"] >= 20
    assert db.get_message_by_name("PLANT_MEASUREMENTS").get_signal_by_name("ModuleTemp").unit == "degC"


def test_bad_log_suffix_is_one_line_naming_the_key(tmp_path):
    allowed = re.escape(", ".join(FORMATS))
    with pytest.raises(ConfigError, match=rf"^bus_log: '.*bus\.txt' has no known log suffix \(allowed: {allowed}\)$"):
        check_bus_log_path(tmp_path / "bus.txt")
    r = subprocess.run([sys.executable, "-m", "btms_hil.cli", "export-mdf", str(tmp_path / "none")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such run folder" in r.stderr
