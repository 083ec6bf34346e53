"""The optional authenticated command profile (dbc.secoc): AES-CMAC against RFC 4493, a
node without the key cannot command, replays and delayed commands are refused, the key
never shows."""
from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

pytest.importorskip("cryptography")

from btms_schema.errors import ConfigError  # noqa: E402
from dbc import MessageMonitor, Packer  # noqa: E402
from dbc.secoc import MAC_BITS, SecOcKey, SecOcSigner, SecOcVerifier, cmac_aes128, main  # noqa: E402

RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")


def test_cmac_matches_rfc4493_examples():
    key = SecOcKey(RFC4493_KEY)
    assert cmac_aes128(key, b"").hex() == "bb1d6929e95937287fa37d129b756746"
    assert cmac_aes128(key, bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")).hex() == \
        "070a16b46b4d4144f79bdd9dd04a287c"


def _command(packer, k, fan=7.5):
    return packer.pack("ECU_FAN_COMMAND", FanVelocityCmd=fan, TemperingPowerCmd=0.0, ControllerMode="PID",
                       ControlStep=k % 65536)


def _deliver(verifier, frame, t, expected=None):
    return verifier.observe(frame.arbitration_id, frame.data, t, expected_freshness=expected)


def test_genuine_commands_authenticate_through_the_e2e_monitor():
    key = SecOcKey(bytes(range(16)))
    ecu, signer, plant = Packer("ECU"), SecOcSigner(key), SecOcVerifier(key)
    monitor = MessageMonitor("PLANT")
    for k in range(40):
        cmd = _command(ecu, k)
        mac = signer.authenticate(cmd, k)
        for f in (cmd, mac):
            assert monitor.update(f.arbitration_id, f.data, float(k)) is not None
        assert _deliver(plant, cmd, float(k)) is None
        r = _deliver(plant, mac, float(k), expected=k)
        assert r.ok and r.command_data == cmd.data and r.freshness == k
    assert plant.counts == {"authenticated": 40, "mac": 0, "stale": 0, "unpaired": 0}


def test_a_node_without_the_key_cannot_command():
    """A spoofer with a valid CRC and counter (the E2E layer accepts its frames) but another
    key, or random MACs: none authenticates (expected 10 000 / 2^28), and the genuine
    command sent in between still does."""
    key = SecOcKey(bytes(range(16)))
    plant = SecOcVerifier(key)
    genuine, spoof = Packer("ECU"), Packer("ECU")
    signer, wrong = SecOcSigner(key), SecOcSigner(SecOcKey(bytes(range(1, 17))))
    rng = np.random.default_rng(4)
    k = 0
    for k in range(1, 10_001):
        fake = _command(spoof, k, fan=0.0)
        _deliver(plant, fake, k)
        forged = wrong.authenticate(fake, k) if k % 2 else spoof.pack(
            "ECU_FAN_COMMAND_MAC", FreshnessValue=k, AuthenticatorMac=int(rng.integers(0, 2 ** MAC_BITS)))
        assert not _deliver(plant, forged, k, expected=k).ok
        if k % 1000 == 0:                         # the genuine ECU, interleaved with the spoofer
            cmd = _command(genuine, k)
            _deliver(plant, cmd, k)
            _deliver(plant, fake, k)              # a spoofed command between the command and its MAC
            r = _deliver(plant, signer.authenticate(cmd, k), k, expected=k)
            assert r.ok and r.command_data == cmd.data
    assert plant.counts["authenticated"] == 10 and plant.counts["mac"] == 10_000
    assert plant.authenticated[0] == cmd.data


def test_replayed_and_delayed_commands_are_stale():
    key = SecOcKey(bytes(range(16)))
    ecu, signer, plant = Packer("ECU"), SecOcSigner(key), SecOcVerifier(key)
    recorded = []
    for k in range(5):
        cmd = _command(ecu, k)
        recorded.append((cmd, signer.authenticate(cmd, k)))
        _deliver(plant, cmd, k)
        assert _deliver(plant, recorded[-1][1], k, expected=k).ok
    old_cmd, old_mac = recorded[1]                # a recorded pair replayed: freshness 1 <= 4
    _deliver(plant, old_cmd, 5.0)
    assert _deliver(plant, old_mac, 5.0, expected=5).reason == "stale"
    # a fresh plant (restarted) still refuses a command recorded 10 samples ago
    late = SecOcVerifier(key)
    _deliver(late, old_cmd, 11.0)
    assert _deliver(late, old_mac, 11.0, expected=11).reason == "stale"
    # an ECU restarted mid-run continues the plant-time freshness: accepted at once
    restarted = SecOcSigner(key)
    cmd = _command(Packer("ECU"), 6)
    _deliver(plant, cmd, 6.0)
    assert _deliver(plant, restarted.authenticate(cmd, 6), 6.0, expected=6).ok


def test_key_file_rules_and_the_key_never_shows(tmp_path, capsys):
    path = tmp_path / "ecu.key"
    key = SecOcKey.generate(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    secret = path.read_text().strip()
    assert len(secret) == 32 and SecOcKey.from_file(path)._key == key._key
    assert secret not in repr(key) and secret not in str(key) and "hidden" in repr(key)
    with pytest.raises(ConfigError, match="exists"):
        SecOcKey.generate(path)
    with pytest.raises(TypeError):
        __import__("pickle").dumps(key)
    os.chmod(path, 0o644)
    with pytest.raises(ConfigError, match="accessible by group/others") as exc:
        SecOcKey.from_file(path)
    assert secret not in str(exc.value)
    bad = tmp_path / "bad.key"
    bad.write_text("not-a-key-" + secret[:8])
    os.chmod(bad, 0o600)
    with pytest.raises(ConfigError, match="32 hex digits") as exc:
        SecOcKey.from_file(bad)
    assert secret[:8] not in str(exc.value)
    assert main(["--new-key", str(tmp_path / "k2")]) == 0
    assert secret not in capsys.readouterr().out


def test_bench_writes_json(tmp_path, capsys):
    out = tmp_path / "secoc.json"
    assert main(["--bench", "--frames", "300", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["frames"] == res["authenticated"] == 300 and res["verify_us_per_frame"] > 0
    print(capsys.readouterr().out)
