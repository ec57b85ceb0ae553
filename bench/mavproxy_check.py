"""MAVProxy (PyPI) against the gateway, scripted: does a stock MAVLink ground station name our
modes and get its commands done?

Starts, each as its own process on loopback: a one-drone fleet SIL (``corequad-sim sil
--fleet 1 --insecure --serial tcp-listen://127.0.0.1:PORT``), ``corequad-gs serve`` on its
relay, ``corequad-gs gateway`` as the service's client (``--mavlink udpout:127.0.0.1:UDP``),
and MAVProxy (``mavproxy.py --master=udpin:127.0.0.1:UDP --nowait``) with its commands
written to its stdin one by one. After each command it waits for what MAVProxy prints
(``Got COMMAND_ACK: … ACCEPTED``, the mode in its prompt) and checks the drone through the
service (``corequad-gs status --json``): its mode and altitude.

The peer is pymavlink doing the same commands against the same gateway in the same run
(``--peer``, on by default): the time from command to COMMAND_ACK as MAVProxy printed it
and as pymavlink received it, and their ratio.

MAVProxy is not a dependency of corequad (it pulls in 1.3 GB); install it in a venv of its
own (``python -m venv /tmp/mp && /tmp/mp/bin/pip install MAVProxy``) and point ``--mavproxy``
at its ``mavproxy.py``.

    python bench/mavproxy_check.py --mavproxy /tmp/mp/bin/mavproxy.py
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time

Step = tuple[str, str, str | None, float | None, tuple[float, float] | None]
STEPS: list[Step] = [
    # (MAVProxy command, what its output must show, the drone's mode after, altitude ≥ m,
    #  where it must then be: north, east m of home, within 0.5 m)
    ("mode GUIDED", r"GUIDED>", "DISARMED", None, None),
    ("arm throttle", r"COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", "ARMED", None, None),
    ("takeoff 3", r"COMMAND_ACK: NAV_TAKEOFF: ACCEPTED", "HOLD", 2.7, None),
    ("mode LOITER", r"LOITER>", "HOLD", 2.7, None),  # holding already: LOITER
    ("mode GUIDED", r"GUIDED>", "GOTO", 2.7, None),  # GUIDED at its position: a GOTO to here
    ("guided {lat} {lon} 3", r"MISSION_ACK|Guided", "GOTO", 2.7, (5.0, 0.0)),  # 5 m north
    # a mission (MISSION_FILE): home, then 5 m east and back to east of home, at 3 m
    ("wp load {mission}", r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", "GOTO", 2.7, None),
    ("wp list", r"Saved 3 waypoints", "GOTO", 2.7, None),  # downloaded back
    ("mode AUTO", r"AUTO>", "HOLD", 2.7, (0.0, 5.0)),  # flown: it holds at the last one
    ("mode LAND", r"LAND>", "LAND", None, None),
]
MISSION_NED = [(5.0, 5.0, -3.0), (0.0, 5.0, -3.0)]  # the mission's waypoints from home
MODE_TIMEOUT_S = 40.0


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Reader:
    """A process's output lines on a queue (read in a thread), kept for the report."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self.queue: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self.queue.put(line)

    def wait_for(self, pattern: str, timeout: float) -> tuple[str | None, float]:
        """The first line matching ``pattern`` within ``timeout`` s, and when it came."""
        deadline = time.monotonic() + timeout
        regex = re.compile(pattern)
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.queue.get(timeout=left)
            except queue.Empty:
                break
            if regex.search(line):
                return line.strip(), time.monotonic()
        return None, time.monotonic()


def status(service: str) -> list:
    out = subprocess.run(
        [sys.executable, "-m", "groundstation.cli", "status", "--json", "--service", service],
        capture_output=True, text=True, timeout=20,
    )  # fmt: skip
    try:
        rows = json.loads(out.stdout)  # `status --json`: the fleet table, a list of rows
    except json.JSONDecodeError:
        return []
    return rows if isinstance(rows, list) else []


def drone(service: str) -> dict:
    rows = status(service)
    return rows[0] if rows else {}


def wait_drone(service: str, mode: str | None, alt: float | None, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    row: dict = {}
    while time.monotonic() < deadline:
        row = drone(service)
        ok_mode = mode is None or row.get("mode") == mode
        ok_alt = alt is None or (row.get("altitude_m") or 0.0) >= alt
        if ok_mode and ok_alt:
            return row
        time.sleep(0.5)
    return row


def pymavlink_peer(udp_port: int) -> list[tuple[str, float | None]]:
    """The same arm and take-off from pymavlink on its own UDP port; ACK times (s)."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink2

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp_port}", source_system=254)
    out: list[tuple[str, float | None]] = []
    try:
        if conn.wait_heartbeat(timeout=20) is None:
            return [("heartbeat", None)]
        for name, command, params in (
            ("disarm", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [0]),
            ("arm", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1]),
            ("disarm", mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [0]),
        ):
            p = [*params, *([0.0] * (7 - len(params)))]
            t0 = time.monotonic()
            conn.mav.command_long_send(1, 1, command, 0, *p)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            ok = ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
            out.append((name, time.monotonic() - t0 if ok else None))
    finally:
        conn.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mavproxy", default=shutil.which("mavproxy.py"),
                        help="MAVProxy's mavproxy.py (default: on PATH)")  # fmt: skip
    parser.add_argument("--no-peer", action="store_true", help="skip the pymavlink peer")
    args = parser.parse_args(argv)
    if not args.mavproxy or not os.path.exists(args.mavproxy):
        parser.error("--mavproxy PATH: MAVProxy's mavproxy.py (pip install MAVProxy)")
    relay, service_port = free_port(), free_port()
    udp, peer_udp = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    service = f"127.0.0.1:{service_port}"
    env = {**os.environ, "CQ_GS_SERVICE": service}
    work = tempfile.mkdtemp(prefix="corequad-mavproxy-")
    py = sys.executable
    procs: list[subprocess.Popen] = []
    failures = 0

    def start(cmd: list[str], **kw) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, cwd=work, env=env, text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, **kw)  # fmt: skip
        procs.append(proc)
        return proc

    try:
        sim = start([py, "-m", "sim_bridge.cli", "sil", "--fleet", "1", "--insecure",
                     "--serial", f"tcp-listen://127.0.0.1:{relay}"])  # fmt: skip
        sim_out = Reader(sim)
        if sim_out.wait_for("drones on the ground", 60)[0] is None:
            raise RuntimeError("the fleet SIL did not start: " + " | ".join(sim_out.lines[-3:]))
        relay_url = f"socket://127.0.0.1:{relay}"
        serve = start([py, "-m", "groundstation.cli", "serve", "--insecure",
                       "--port", relay_url, "--log", "serve.jsonl"])  # fmt: skip
        Reader(serve)
        deadline = time.monotonic() + 90
        while not ((row := drone(service)).get("health") == [] and (row.get("gnss_fix") or 0) >= 3):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the drone is not ready to arm: {row}")
            time.sleep(0.5)
        mavlink = ["--mavlink", f"udpout:127.0.0.1:{udp}"]
        if not args.no_peer:
            mavlink += ["--mavlink", f"udpout:127.0.0.1:{peer_udp}"]
        gateway = start([py, "-m", "groundstation.cli", "gateway", *mavlink])
        gw_out = Reader(gateway)
        if gw_out.wait_for("a client of the corequad-gs service", 30)[0] is None:
            raise RuntimeError(
                "the gateway is not the service's client: " + " | ".join(gw_out.lines)
            )
        peer = [] if args.no_peer else pymavlink_peer(peer_udp)
        mp = start([args.mavproxy, f"--master=udpin:127.0.0.1:{udp}", "--target-system=1",
                    "--nowait"], stdin=subprocess.PIPE)  # fmt: skip
        mp_out = Reader(mp)
        if mp_out.wait_for(r"online system 1|Detected vehicle 1", 60)[0] is None:
            raise RuntimeError("MAVProxy did not see the drone: " + " | ".join(mp_out.lines[-5:]))
        print("| MAVProxy command | MAVProxy printed | ACK after | drone after | meets |")
        print("|---|---|---|---|---|")
        acks: list[float] = []
        home = drone(service).get("home")
        if not home:
            raise RuntimeError("the drone reports no home: no geodetic goto to try")
        from groundstation.geodesy import ned_to_geodetic

        lat, lon, _ = ned_to_geodetic(home[0], home[1], home[2], 5.0, 0.0, 0.0)
        mission = os.path.join(work, "mission.txt")
        with open(mission, "w") as f:  # QGC WPL 110, as MAVProxy's wp save writes it
            f.write("QGC WPL 110\n")
            f.write(f"0\t1\t0\t16\t0\t0\t0\t0\t{home[0]:.7f}\t{home[1]:.7f}\t{home[2]:.3f}\t1\n")
            for seq, (n, e, d) in enumerate(MISSION_NED, start=1):
                wlat, wlon, _ = ned_to_geodetic(home[0], home[1], home[2], n, e, d)
                f.write(f"{seq}\t0\t3\t16\t0\t0\t0\t0\t{wlat:.7f}\t{wlon:.7f}\t{-d:.3f}\t1\n")
        for command, expect, mode, alt, where in STEPS:
            assert mp.stdin is not None
            command = command.format(lat=f"{lat:.7f}", lon=f"{lon:.7f}", mission=mission)
            t0 = time.monotonic()
            mp.stdin.write(command + "\n")
            mp.stdin.flush()
            line, at = mp_out.wait_for(expect, 30)
            row = wait_drone(service, mode, alt, MODE_TIMEOUT_S)

            def off(r: dict, where: tuple[float, float]) -> float:
                n, e = (r.get("position_ned_m") or [math.inf, math.inf])[:2]
                return math.hypot(n - where[0], e - where[1])

            if where is not None:  # it flies there
                deadline = time.monotonic() + MODE_TIMEOUT_S
                while off(row, where) > 0.5 and time.monotonic() < deadline:
                    time.sleep(0.5)
                    row = drone(service)
            got_mode, got_alt = row.get("mode"), row.get("altitude_m")
            ok = line is not None and (mode is None or got_mode == mode)
            ok = ok and (alt is None or (got_alt or 0.0) >= alt)
            ok = ok and (where is None or off(row, where) <= 0.5)
            failures += not ok
            if line is None:  # what MAVProxy said instead, for the report
                print("  MAVProxy's last lines: " + " | ".join(mp_out.lines[-6:]), flush=True)
            ack = f"{(at - t0) * 1000:.0f} ms" if line and "COMMAND_ACK" in line else "–"
            if line and "COMMAND_ACK" in line:
                acks.append(at - t0)
            alt_text = "?" if got_alt is None else f"{got_alt:.2f}"
            north, east = (row.get("position_ned_m") or [math.nan, math.nan])[:2]
            shown = command.replace(mission, "mission.txt")
            print(f"| `{shown}` | {line or 'NOTHING'} | {ack} | {got_mode}, {alt_text} m, "
                  f"N {north:.2f} E {east:.2f} m "
                  f"| {'yes' if ok else 'NO'} |", flush=True)  # fmt: skip
        if peer:
            times = [t for _, t in peer if t is not None]
            told = [f"{n} " + ("FAILED" if t is None else f"{t * 1000:.0f} ms") for n, t in peer]
            print(f"\npymavlink peer: {', '.join(told)}")
            if times and acks:
                mp_med, peer_med = sorted(acks)[len(acks) // 2], sorted(times)[len(times) // 2]
                print(f"ACK time, MAVProxy median / pymavlink median: {mp_med * 1000:.0f} ms / "
                      f"{peer_med * 1000:.0f} ms = {mp_med / peer_med:.2f}×")  # fmt: skip
            failures += sum(t is None for _, t in peer)
    except RuntimeError as exc:
        print(f"mavproxy_check: {exc}", file=sys.stderr)
        failures += 1
    finally:
        for proc in reversed(procs):
            with contextlib.suppress(OSError):
                if proc.stdin is not None:
                    proc.stdin.close()
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(work, ignore_errors=True)
    print(f"\n{failures} step(s) failed" if failures else "\nevery step met its check")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
