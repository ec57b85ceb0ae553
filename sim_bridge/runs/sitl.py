"""A stock Betaflight SITL binary as a run's flight controller: provisioned, started, stopped.

``corequad-sim sil SCENARIO --fc betaflight-sitl --sitl PATH`` flies a scenario against the
SITL build at PATH (``make TARGET=SITL`` in a Betaflight tree gives
``obj/main/betaflight_SITL.elf``; docs/betaflight-sitl.md) without further set-up:

1. **A private network.** SITL binds its UDP and TCP ports on every address, also while it
   provisions a configuration, so the run re-executes itself in a new network namespace with
   only the loopback interface up (``unshare -n``, or ``unshare -r -n`` for a user without
   root where user namespaces are allowed) and everything that talks to SITL runs inside it.
   Without a namespace the run refuses: nothing is started on the host's interfaces.
2. **The configuration**, Betaflight's own way: ``PATH --config FILE`` runs the CLI lines of
   :data:`CONFIG` and saves ``eeprom.bin`` in the working directory (SITL keeps its
   configuration there). The lines are what corequad's firmware needs of any Betaflight: the
   receiver over MSP, ARM and ANGLE on AUX1 and AUX2, the yaw direction of the thesis's
   propellers, and a second MSP port (UART2, TCP 5762) on which the bridge reads SITL's
   clock. A working directory given with ``--sitl-dir`` keeps its ``eeprom.bin`` across runs
   (provisioned once); by default each run provisions a fresh temporary one.
3. **The process**: started in the working directory with its output line-buffered into
   ``sitl.log`` there, with a timer slack of :data:`SITL_TIMER_SLACK_NS` (below), waited for
   until its MSP port accepts, stopped (SIGTERM, then SIGKILL) when the flight ends, whatever
   its outcome.

Why the timer slack: SITL's main loop is ``scheduler(); delayMicroseconds_real(50)`` (its
``main.c``), and Linux lets a normal thread's ``nanosleep`` end up to its timer slack (50 µs
by default, inherited from the parent) late. A loop of about 110 µs against 4.5's 8 kHz
virtual gyro (125 µs; master's SITL runs it at 1 kHz) leaves the scheduler almost no room
after the gyro, filter and PID tasks, and its other tasks starve: measured here with
Betaflight's ``tasks`` command on 4.5.5 SITL, SERIAL ran at 21–24 Hz (of 100), ATTITUDE at
29–31 Hz, ACC at 240–281 Hz (of 1000) — the MSP link then answers some 20 requests a second
and the receiver times out. With a 1 µs slack the same binary ran SERIAL at 98–99 Hz,
ATTITUDE at 99 Hz and ACC at 947 Hz. The slack is set for SITL only (the calling thread's
is restored after the start).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TextIO

from sim_bridge.fc.betaflight_sitl import MSP_UART, TCP_BASE_PORT
from sim_bridge.runs.pacing import timer_slack

SITL_TIMER_SLACK_NS = 1000
"""The timer slack SITL is started with (ns; Linux's default is 50,000: module docstring)."""

__all__ = [
    "CONFIG",
    "CONFIG_4_5",
    "IN_NAMESPACE_ENV",
    "SITL_TIMER_SLACK_NS",
    "SitlError",
    "build",
    "has_config_option",
    "is_source_tree",
    "private_network_command",
    "provision",
    "provision_over_cli",
    "reexec_in_private_network",
    "running_sitl",
]

CONFIG = """\
# corequad: what the ESP32 firmware needs of Betaflight (docs/betaflight-sitl.md)
feature -RX_UDP
feature RX_MSP
aux 0 0 0 1700 2100 0 0
aux 1 1 1 1700 2100 0 0
set yaw_motors_reversed = ON
set msp_uart_2 = UART2
save
"""
"""The CLI lines ``--config`` applies: RC over MSP (master's SITL reads UDP RC by default),
ARM on AUX1 and ANGLE on AUX2 at 1700–2100 µs, the thesis's propeller directions, MSP on
UART2 for the clock probe. Master's CLI names ports by feature (``msp_uart_2``); 4.5 and
older have the ``serial`` command instead and their SITL defaults to RX_MSP already."""

CONFIG_4_5 = """\
# corequad: what the ESP32 firmware needs of Betaflight 4.5 (docs/betaflight-sitl.md)
aux 0 0 0 1700 2100 0 0
aux 1 1 1 1700 2100 0 0
set yaw_motors_reversed = ON
set motor_pwm_protocol = PWM
serial 1 1 115200 57600 0 115200
save
"""
"""The same for a 4.5 SITL, typed into its CLI over TCP 5761 (4.5's SITL has no
``--config``): it reads RC over MSP by default; its motor protocol defaults to DISABLED (no
DSHOT in SITL: arming refused with MOTOR_PROTOCOL), so PWM; ``serial 1 1 …`` puts MSP on
UART2 (port identifier 1, function mask 1 = MSP)."""

PIN_ENV = "CQ_SITL_PIN"  # "0": leave SITL's threads where the kernel puts them
IN_NAMESPACE_ENV = "COREQUAD_SITL_NETNS"  # set in the re-executed run: already private
CONFIG_FILE = "corequad-sitl.txt"
EEPROM = "eeprom.bin"  # where SITL keeps its configuration (its working directory)
START_TIMEOUT_S = 15.0
START_ATTEMPTS = 3
CLI_ENTER_TIMEOUT_S = 3.0


class SitlError(Exception):
    """SITL could not be provisioned, started or isolated; the message says why."""


SITL_BINARY = Path("obj/main/betaflight_SITL.elf")  # where `make TARGET=SITL` puts it
BUILD_LOG = "corequad-sitl-build.log"
_SUBMODULE_MARKERS = ("src/config/.git", "lib/modules/dronecan/libcanard/.git")


def is_source_tree(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a Betaflight source tree (a Makefile and ``src/main``)."""
    p = Path(path)
    return p.is_dir() and (p / "Makefile").is_file() and (p / "src" / "main").is_dir()


def build(tree: str | os.PathLike[str], *, jobs: int | None = None) -> Path:
    """Build SITL in the Betaflight source ``tree`` with its own ``make TARGET=SITL`` and
    return the binary. Two things a tree without its git submodules needs (an archive, a
    shallow copy): an empty marker ``.git`` in ``src/config`` and
    ``lib/modules/dronecan/libcanard``, or ``make`` tries to fetch them (SITL uses neither);
    and, for 4.5 and older, ``ARM_SDK_DIR`` naming any directory, as their Makefile looks for
    an ARM compiler even for SITL. The output goes to ``corequad-sitl-build.log`` in the
    tree; :class:`SitlError` with its last lines if ``make`` fails."""
    root = Path(tree).resolve()
    if not is_source_tree(root):
        raise SitlError(f"{root} is not a Betaflight source tree (no Makefile and src/main)")
    make = shutil.which("make")
    if make is None:
        raise SitlError("building SITL needs make (and a C compiler)")
    for marker in _SUBMODULE_MARKERS:
        folder = (root / marker).parent
        if not (root / marker).exists() and not any(folder.glob("*")):
            folder.mkdir(parents=True, exist_ok=True)
            (root / marker).touch()
    cmd = [make, "TARGET=SITL", f"-j{jobs or os.cpu_count() or 1}"]
    with tempfile.TemporaryDirectory(prefix="corequad-no-arm-sdk-") as no_sdk:
        if "ARM_SDK_DIR" in _read(root / "mk" / "tools.mk"):
            cmd.append(f"ARM_SDK_DIR={no_sdk}")
        with (root / BUILD_LOG).open("w", encoding="utf-8") as log:
            log.write(" ".join(cmd) + "\n")
            log.flush()
            done = subprocess.run(cmd, cwd=root, stdout=log, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        tail = _read(root / BUILD_LOG).strip().splitlines()[-3:]
        raise SitlError(f"make TARGET=SITL failed in {root} (exit {done.returncode}): "
                        + " | ".join(tail))  # fmt: skip
    return _check_binary(root / SITL_BINARY)


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def _check_binary(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if not p.is_file() or not os.access(p, os.X_OK):
        raise SitlError(f"no SITL binary at {p} (build it: make TARGET=SITL; see "
                        "docs/betaflight-sitl.md)")  # fmt: skip
    return p.resolve()


def private_network_command(argv: Sequence[str]) -> list[str]:
    """``argv`` run in a new network namespace whose only interface, loopback, is up."""
    unshare = shutil.which("unshare")
    ip = shutil.which("ip")
    if unshare is None or ip is None:
        raise SitlError("a private network needs unshare and ip (util-linux, iproute2)")
    user = [] if os.geteuid() == 0 else ["-r"]  # an unprivileged user: a user namespace too
    script = f'{ip} link set lo up && exec "$@"'
    return [unshare, *user, "-n", "sh", "-c", script, "sh", *argv]


def has_config_option(binary: str | os.PathLike[str]) -> bool:
    """Whether this SITL build takes ``--config FILE`` (master does; 4.5 takes its first
    argument as the simulator's IP address and would start, not provision)."""
    return b"--config" in Path(binary).read_bytes()


def provision(binary: str | os.PathLike[str], workdir: str | os.PathLike[str]) -> Path:
    """Write :data:`CONFIG` into ``workdir`` and apply it with ``binary --config`` (in a
    private network: SITL binds its ports while it provisions); returns ``eeprom.bin``. A
    SITL without ``--config`` (4.5) is provisioned through its CLI instead
    (:func:`provision_over_cli`)."""
    exe = _check_binary(binary)
    if not has_config_option(exe):
        return provision_over_cli(exe, workdir)
    wd = Path(workdir)
    wd.mkdir(parents=True, exist_ok=True)
    (wd / CONFIG_FILE).write_text(CONFIG, encoding="utf-8")
    cmd = [str(exe), "--config", CONFIG_FILE]
    if os.environ.get(IN_NAMESPACE_ENV) != "1":
        cmd = private_network_command(cmd)
    try:
        done = subprocess.run(cmd, cwd=wd, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SitlError(f"provisioning {exe} failed: {exc}") from None
    log = done.stdout + done.stderr
    (wd / "provision.log").write_text(log, encoding="utf-8")
    eeprom = wd / EEPROM
    if done.returncode != 0 or not eeprom.is_file():
        tail = " | ".join(line for line in log.splitlines()[-3:] if line.strip())
        raise SitlError(f"{exe} --config {CONFIG_FILE} did not save {eeprom} "
                        f"(exit {done.returncode}: {tail})")  # fmt: skip
    rejected = [line for line in log.splitlines() if "###ERROR" in line or "Invalid" in line]
    if rejected:
        raise SitlError(f"SITL refused a configuration line: {rejected[0].strip()}")
    return eeprom


def provision_over_cli(binary: str | os.PathLike[str], workdir: str | os.PathLike[str]) -> Path:
    """Start SITL in ``workdir``, type :data:`CONFIG_4_5` into its CLI on TCP 5761 ("#"
    enters the CLI, each line is answered before the next; ``save`` writes ``eeprom.bin``
    and SITL exits, as a board reboots), and return ``eeprom.bin``. Only inside the private
    network: this process must reach SITL's port."""
    if os.environ.get(IN_NAMESPACE_ENV) != "1":
        raise SitlError("a SITL without --config is provisioned inside the private network "
                        "only (run it with --sitl, or provision it by hand)")  # fmt: skip
    exe = _check_binary(binary)
    wd = Path(workdir)
    wd.mkdir(parents=True, exist_ok=True)
    (wd / CONFIG_FILE).write_text(CONFIG_4_5, encoding="utf-8")
    transcript: list[str] = []
    with (wd / "provision.log").open("w", encoding="utf-8") as log:
        proc, cli, greeting = _start_answering([str(exe)], wd, log, _cli_enter)
        try:
            with cli:
                transcript.append(greeting)
                for line in CONFIG_4_5.splitlines():
                    if not line.strip() or line.startswith("#"):
                        continue
                    if line.strip() == "save":
                        transcript.append(_cli_save(cli))
                        break
                    answer = _cli_exchange(cli, line)
                    transcript.append(answer)
                    if "###ERROR" in answer or "Invalid" in answer:
                        raise SitlError(f"SITL refused a configuration line: {line!r}: "
                                        f"{answer.strip().splitlines()[-2:]}")  # fmt: skip
            try:
                proc.wait(10)  # save: the configuration written, SITL resets (exits)
            except subprocess.TimeoutExpired:
                raise SitlError("SITL did not reset after save in its CLI") from None
        except OSError as exc:
            raise SitlError(f"provisioning {exe} through its CLI failed: {exc}") from None
        finally:
            log.write("\n".join(transcript))
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    eeprom = wd / EEPROM
    if not eeprom.is_file():
        raise SitlError(f"SITL's CLI did not save {eeprom}")
    return eeprom


def _cli_enter() -> tuple[socket.socket, str]:
    """A connection to UART1 in CLI mode and what "#" was answered with, or
    :class:`SitlError`."""
    sock = _connect_uart1()
    try:
        return sock, _cli_exchange(sock, "#", timeout_s=CLI_ENTER_TIMEOUT_S)
    except (SitlError, OSError):
        sock.close()
        raise SitlError("SITL's CLI did not answer '#'") from None


def _msp_answers() -> tuple[socket.socket, str]:
    """A connection to UART1 that answered MSP_API_VERSION, or :class:`SitlError`."""
    from protocol import msp

    sock = _connect_uart1()
    parser = msp.MspParser(msp.DIR_REPLY + msp.DIR_ERROR)
    try:
        sock.sendall(msp.encode_request(msp.MSP_API_VERSION))
        deadline = time.monotonic() + CLI_ENTER_TIMEOUT_S
        while (left := deadline - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                data = sock.recv(4096)
            except TimeoutError:
                break
            if not data:
                break
            if list(parser.feed(data)):
                return sock, ""
    except OSError:
        pass
    sock.close()
    raise SitlError("SITL's MSP port did not answer MSP_API_VERSION")


def _connect_uart1() -> socket.socket:
    time.sleep(0.2)  # the previous client (the port check): let SITL drop it
    return socket.create_connection(("127.0.0.1", TCP_BASE_PORT + MSP_UART), 5.0)


def _start_answering(
    cmd: list[str], wd: Path, log: TextIO, probe: Callable[[], tuple[socket.socket, str]]
) -> tuple[subprocess.Popen, socket.socket, str]:
    """Start SITL until its UART1 answers ``probe``; the process, the probe's connection
    and what it said. Now and then a 4.5.5 SITL listens on TCP 5761 and never takes a
    connection there (its log stops at "bind port 5761 for UART1", no "New connection";
    measured: 1 in 8 provisioning starts, 2 of 12 benchmark runs); a start whose UART1 does
    not answer is stopped and SITL started again, up to :data:`START_ATTEMPTS` times. Why
    SITL's TCP thread misses the socket was not found (its ``dyad`` streams are created on
    the main thread and polled on the TCP thread without a lock)."""
    why = ""
    for attempt in range(1, START_ATTEMPTS + 1):
        proc = _start(cmd, wd, log)
        try:
            _wait_for_port(TCP_BASE_PORT + MSP_UART, proc, START_TIMEOUT_S)
            return (proc, *probe())
        except SitlError as exc:
            why = str(exc)
            log.write(f"\n# corequad: start {attempt}: {why}; SITL stopped\n")
            log.flush()
            proc.kill()
            proc.wait(5)
    raise SitlError(f"{why} ({START_ATTEMPTS} starts tried)")


def _cli_save(sock: socket.socket, timeout_s: float = 10.0) -> str:
    """``save``, and what SITL says until it resets (it closes the connection)."""
    sock.sendall(b"save\n")
    out = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        except OSError:
            break  # reset by the rebooting SITL
        if not data:
            break
        out += data
    return out.decode("ascii", "replace")


def _cli_exchange(sock: socket.socket, line: str, timeout_s: float = 5.0) -> str:
    """Send one CLI line and read until the CLI prompts again ("\n# ")."""
    sock.sendall(line.encode() + (b"" if line == "#" else b"\n"))  # "#" alone enters the CLI
    out = b""
    deadline = time.monotonic() + timeout_s
    while not out.endswith(b"\n# "):
        left = deadline - time.monotonic()
        if left <= 0:
            raise SitlError(f"SITL's CLI did not answer {line!r} (got {out[-80:]!r})")
        sock.settimeout(left)
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        if not data:
            raise SitlError(f"SITL closed its CLI after {line!r}")
        out += data
    return out.decode("ascii", "replace")


def _start(cmd: list[str], wd: Path, log) -> subprocess.Popen:
    """Start SITL in ``wd`` with its output to ``log``, with a timer slack of
    :data:`SITL_TIMER_SLACK_NS` (module docstring)."""
    with timer_slack(SITL_TIMER_SLACK_NS):
        return subprocess.Popen(cmd, cwd=wd, stdout=log, stderr=subprocess.STDOUT)


def _wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SitlError(f"SITL exited (code {proc.returncode}) before its MSP port opened")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise SitlError(f"SITL's MSP port {port} did not open within {timeout_s:g} s")


@contextlib.contextmanager
def running_sitl(binary: str | os.PathLike[str],
                 workdir: str | os.PathLike[str] | None = None) -> Iterator[Path]:  # fmt: skip
    """Provision (unless ``workdir`` has its ``eeprom.bin``) and start SITL; yields the
    working directory; stops SITL on the way out. Call it inside the private network (the
    re-executed run, :data:`IN_NAMESPACE_ENV`)."""
    if os.environ.get(IN_NAMESPACE_ENV) != "1":
        raise SitlError("SITL is started only inside a private network namespace")
    exe = _check_binary(binary)
    with contextlib.ExitStack() as stack:
        if workdir is None:
            workdir = stack.enter_context(tempfile.TemporaryDirectory(prefix="corequad-sitl-"))
        wd = Path(workdir)
        if not (wd / EEPROM).is_file():
            provision(exe, wd)
        stdbuf = shutil.which("stdbuf")
        cmd = [stdbuf, "-oL", str(exe)] if stdbuf else [str(exe)]
        log = stack.enter_context((wd / "sitl.log").open("w", encoding="utf-8"))
        proc, probe, _ = _start_answering(cmd, wd, log, _msp_answers)
        try:
            probe.close()  # the probe is a client the SITL UART takes and drops
            if os.environ.get(PIN_ENV, "1") != "0":
                stack.enter_context(_main_thread_alone(proc.pid, log))
            time.sleep(0.2)
            yield wd
        finally:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


@contextlib.contextmanager
def _main_thread_alone(pid: int, log: TextIO) -> Iterator[None]:
    """SITL's main thread on a core of its own, its other threads and this process on the
    rest, while the flight runs (Linux, two cores or more; else nothing changes).

    SITL sets its clock rate from each state packet as Δsim over the wall time since the
    previous one (module docstring of ``sim_bridge.fc.betaflight_sitl``): two packets its
    UDP thread reads back to back — because that thread waited for a core while a packet
    queued — give a rate of hundreds, and SITL's clock leaps by as much as a second before
    the next packet. 4.5's main thread runs its 8 kHz gyro loop without pause, so on two
    cores the UDP thread waits behind it and the bridge (measured: SITL's clock p99 1.46 and
    1.49 in 2 of 6 square runs, a disarm in the air in one); with the main thread alone on
    its core the UDP thread wakes on the bridge's core, where the bridge has just sent the
    packet and sleeps."""
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        yield
        return
    main, rest = {cpus[-1]}, set(cpus[:-1])
    ours = [int(t) for t in os.listdir("/proc/self/task")]
    before = {t: os.sched_getaffinity(t) for t in ours}
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setaffinity(int(tid), main if int(tid) == pid else rest)
        for tid in ours:
            os.sched_setaffinity(tid, rest)
        log.write(f"\n# corequad: SITL's main thread on CPU {cpus[-1]}, the rest on "
                  f"{sorted(rest)}\n")  # fmt: skip
        log.flush()
    except OSError as exc:
        log.write(f"\n# corequad: CPU affinity not set ({exc})\n")
    try:
        yield
    finally:
        for tid, mask in before.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, mask)


def reexec_in_private_network(argv: Sequence[str]) -> int:
    """Run ``python -m sim_bridge.cli argv`` again inside a private network namespace and
    return its exit status (the output is the child's)."""
    try:
        probe = subprocess.run(private_network_command(["true"]), capture_output=True, text=True)
    except OSError as exc:
        raise SitlError(f"cannot make a private network namespace ({exc})") from None
    if probe.returncode != 0:
        why = probe.stderr.strip().splitlines()[-1:] or [f"exit {probe.returncode}"]
        raise SitlError(f"cannot make a private network namespace (unshare: {why[0]}); "
                        "run SITL yourself as docs/betaflight-sitl.md says")  # fmt: skip
    cmd = private_network_command([sys.executable, "-m", "sim_bridge.cli", *argv])
    env = {**os.environ, IN_NAMESPACE_ENV: "1"}
    return subprocess.run(cmd, env=env).returncode
