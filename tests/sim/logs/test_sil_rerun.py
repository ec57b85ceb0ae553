"""A whole SIL flight recorded and flown again by the firmware on the replay HAL: bit for bit
the same outputs; a flipped bit in a recorded sensor byte is reported as a divergence."""

import json
import subprocess
import sys

import pytest

from sim_bridge.logs.cqlog import LogReader
from sim_bridge.logs.rerun import is_sil_log, rerun_sil
from sim_bridge.runs.sil import SilConfig, run


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("sil") / "hover.cqlog"
    r = run(SilConfig(scenario="hover", sensors="chips", fc="virtual", seed=2, duration_s=10,
                      record=path))  # fmt: skip
    return path, r


def test_the_rerun_reproduces_the_recorded_flight_bit_for_bit(recorded):
    path, r = recorded
    assert is_sil_log(path)
    assert [name for _, name in r.mode_changes][:3] == ["DISARMED", "ARMED", "TAKEOFF"]
    again = rerun_sil(path)
    assert again.ok and again.ended == "complete"
    assert again.digest == again.recorded_digest == r.metrics["firmware_digest"]
    assert again.ticks == 10_000 and again.commands >= 2
    s = again.summary
    assert s.i2c_transactions > 1000 and s.uart_writes > 400 and s.uart_reads > 500


def _flip(path, out, predicate, byte_index, bit):
    """Copy the log, flipping ``bit`` of byte ``byte_index`` of the first event matching."""
    lines = path.read_text().splitlines(keepends=True)
    for i, line in enumerate(lines[1:], 1):
        obj = json.loads(line)
        if predicate(obj):
            key = "rd" if obj["kind"] == "i2c" else "data"
            data = bytearray.fromhex(obj[key])
            data[byte_index] ^= 1 << bit
            obj[key] = data.hex()
            lines[i] = json.dumps(obj) + "\n"
            break
    else:
        raise AssertionError("no event to flip")
    out.write_text("".join(lines))
    return obj["t"]


def test_a_flipped_bit_in_a_barometer_reading_is_reported(recorded, tmp_path):
    path, _ = recorded
    bad = tmp_path / "flipped.cqlog"
    t = _flip(path, bad, lambda o: o["kind"] == "i2c" and o["addr"] == 0x77 and o["t"] > 6_000_000
              and len(bytes.fromhex(o["rd"])) == 3, 1, 3)  # fmt: skip
    again = rerun_sil(bad)
    assert not again.ok and again.diverged
    d = again.summary.divergence
    if d is not None:  # the first byte written differently (the sticks to the FC)
        assert d.t_us >= t and "fc" in str(d)
    else:
        assert again.ended == "outputs differ" and again.digest != again.recorded_digest


def test_an_altered_fc_reply_with_a_good_checksum_is_reported(recorded, tmp_path):
    path, _ = recorded
    lines = path.read_text().splitlines(keepends=True)
    events = [json.loads(line) for line in lines[1:]]
    fc_rx = [i for i, o in enumerate(events, 1)
             if o["kind"] == "uart" and o["port"] == "fc" and o["dir"] == "rx"]  # fmt: skip
    for n, i in enumerate(fc_rx[:-1]):  # noqa: B007 (n is used after the loop)
        o = events[i - 1]
        # an MSP_ATTITUDE reply (24 4d 3e 06 6c roll pitch yaw ck) in flight; at 115200 baud
        # its 12 bytes take 1.04 ms, so the checksum may come in the next tick's read
        if o["t"] > 2_500_000 and o["data"].startswith("244d3e066c") and len(o["data"]) >= 22:
            break
    else:
        raise AssertionError("no MSP_ATTITUDE reply in the log")
    stream = bytearray.fromhex(o["data"])
    nxt = events[fc_rx[n + 1] - 1]
    tail = bytearray.fromhex(nxt["data"])
    frame = (stream + tail)[:12]
    frame[5] ^= 0x40  # the roll's low byte: 6.4° more or less
    ck = 0
    for byte in frame[3:11]:
        ck ^= byte
    frame[11] = ck  # a sound frame the parser takes
    whole = frame + (stream + tail)[12:]
    o["data"] = whole[: len(stream)].hex()
    if len(stream) < 12:
        nxt["data"] = whole[len(stream) :].hex()
    out = [lines[0]] + [json.dumps(e) + "\n" for e in events]
    bad = tmp_path / "altered-fc.cqlog"
    bad.write_text("".join(out))
    again = rerun_sil(bad)
    assert again.diverged and not again.ok


def test_replay_rerun_on_the_command_line(recorded):
    path, r = recorded
    out = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "replay", "--rerun", str(path)],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "reproduced the recorded flight" in out.stdout
    assert r.metrics["firmware_digest"] in out.stdout
    end = list(LogReader(path))[-1]
    assert end.digest == r.metrics["firmware_digest"]
