"""corequad-sim decode: captures in, one line per message out, a summary on stderr."""

import io
import json
import subprocess
import sys
from pathlib import Path

import pytest

from protocol import msp
from sim_bridge import cli

DATA = Path(__file__).resolve().parents[2] / "data"


def run(argv, capsys, stdin: bytes | None = None, monkeypatch=None):
    if stdin is not None:
        monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(stdin)))
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out.splitlines(), err


def test_ubx_capture_json(capsys):
    code, lines, err = run(["decode", "--json", str(DATA / "ublox-neo-m8n.log")], capsys)
    assert code == 0
    records = [json.loads(line) for line in lines]
    names = [r["msg"] for r in records]
    assert (names.count("NAV-PVT"), names.count("NAV-TIMEGPS"), names.count("NAV-SAT")) == (
        24,
        23,
        5,
    )
    pvt = next(r for r in records if r["msg"] == "NAV-PVT")
    assert pvt["protocol"] == "ubx" and "talker" not in pvt
    # First NAV-PVT of the capture (gpsd's .chk reports lat -34.9062263, lon 138.6081197).
    assert pvt["fields"]["lat"] == -349062263 and pvt["fields"]["lon"] == 1386081197
    assert "ubx:NAV-PVT: 24" in err and "ubx:NAV-SAT: 5" in err
    assert "truncated: 1 events" in err  # the cut-off last frame
    assert "unknown_start: 1 events" in err  # the gpsd comment header


def test_nmea_capture_text(capsys):
    code, lines, err = run(["decode", "--protocol", "nmea", str(DATA / "neo-m8n.log")], capsys)
    assert code == 0 and len(lines) == 293
    assert lines[3].startswith("nmea GNGLL lat=4404.14066 NS=N lon=12118.85481 EW=W")
    assert "nmea:GPGSV: 88" in err and "nmea:GNGGA: 23" in err


def test_mixed_capture_auto_json_has_talker(capsys):
    _code, lines, _ = run(["decode", "--json", str(DATA / "pygpsdata-MIXED3.log")], capsys)
    records = [json.loads(line) for line in lines]
    assert [(r["protocol"], r["msg"]) for r in records[:3]] == [
        ("ubx", "NAV-PVT"),
        ("nmea", "GGA"),
        ("nmea", "GSA"),
    ]
    assert records[1]["talker"] == "GP" and records[1]["fields"]["numSV"] == 7


def test_msp_dump_from_stdin_is_sniffed(capsys, monkeypatch):
    dump = (
        msp.encode_request(msp.MSP_ATTITUDE)
        + msp.encode_response(
            msp.MSP_ATTITUDE, msp.encode_payload("MSP_ATTITUDE", roll=-123, pitch=45, yaw=270)
        )
        + b"\xff\xfe"
        + msp.encode_response(msp.MSP_API_VERSION, bytes([0, 1, 46]))
    )
    code, lines, err = run(["decode", "--json", "-"], capsys, stdin=dump, monkeypatch=monkeypatch)
    records = [json.loads(line) for line in lines]
    assert code == 0 and [r["msg"] for r in records] == [
        "MSP_ATTITUDE",
        "MSP_ATTITUDE",
        "MSP_API_VERSION",
    ]
    assert records[1]["fields"] == {"roll": -123, "pitch": 45, "yaw": 270}
    assert "unknown_start: 1 events, 2 bytes" in err


def test_missing_file_is_one_line_exit_1(capsys, tmp_path):
    code, lines, err = run(["decode", str(tmp_path / "absent.ubx")], capsys)
    assert code == 1 and lines == []
    assert len(err.strip().splitlines()) == 1 and "absent.ubx" in err


def test_unreadable_path_is_one_line_exit_1(capsys, tmp_path):
    code, _, err = run(["decode", str(tmp_path)], capsys)  # a directory
    assert code == 1 and len(err.strip().splitlines()) == 1


def test_bad_protocol_choice_exits_2(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["decode", "--protocol", "sbf", "x"])
    assert exit_.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


def test_closed_pipe_is_not_an_error(tmp_path):
    big = (DATA / "neo-m8n.log").read_bytes() * 200
    capture = tmp_path / "big.nmea"
    capture.write_bytes(big)
    script = Path(sys.executable).parent / "corequad-sim"
    proc = subprocess.run(
        f"'{script}' decode '{capture}' | head -n 2", shell=True, capture_output=True, text=True
    )
    assert proc.stdout.count("\n") == 2
    assert "Traceback" not in proc.stderr and "Broken pipe" not in proc.stderr
