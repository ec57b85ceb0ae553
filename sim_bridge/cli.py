"""``corequad-sim``: the simulated world's command line.

Subcommands:
  sil      fly a scenario in software-in-the-loop (the default job: sil demo)
  sweep    sweep cor: the wall scenario over approach speeds, in parallel (CoR, CSV, plot)
  fit      fit contact: the contact damping (and K, n) by least squares to a measured CoR
  decode   decode a raw UBX / NMEA / MSP byte capture, one line (or JSON object) per message
  vectors  write golden vectors of the fixed-point flight logic for a C port
  build-c  build the C twin of the flight logic (cffi) and replay golden vectors through it
  record   run the sensor drivers against the virtual chips over a scripted flight, to a cqlog
  replay   decode a cqlog chip by chip (default), or rerun our drivers on it (--rerun)
  bridge   bridge hil: the plant to a flight controller in MAVLink HIL mode
Errors are one line on stderr: exit 2 for a bad command line, 1 for a failed job.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

PROG = "corequad-sim"


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (usage goes to --help)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def package_version() -> str:
    try:
        return metadata.version("corequad")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="The simulated world of corequad: plant, virtual chips, bridges, tools.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    from sim_bridge.logs.capture import PROTOCOLS

    sil = sub.add_parser(
        "sil",
        help="run the software-in-the-loop simulation of a scenario",
        description=(
            "Fly a scenario in software-in-the-loop: the plant with its soft-impact physics, "
            "the virtual sensor chips read by the firmware's drivers and the virtual F411 "
            "flown by the firmware over MSP, in lockstep at 1 kHz (see docs/sil.md). Prints "
            "the scenario's metrics and writes a plot (and, with --out, the time series and "
            "metrics). "
            "Scenarios: demo (default: take-off, a short square, a wall impact at 2 m/s, "
            "recovery, landing), hover, square (the thesis's 10 m square), wall (--speed), "
            "freefall (motors cut at 3 m), abort (ABORT at 3 m)."
        ),
    )
    sil.add_argument(
        "scenario", nargs="?", default="demo", choices=SCENARIO_NAMES, metavar="SCENARIO",
        help=f"one of {', '.join(SCENARIO_NAMES)} (default demo)",
    )  # fmt: skip
    sil.add_argument("--duration", type=_positive_float, metavar="S", help="simulated seconds")
    sil.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    sil.add_argument(
        "--sensors", choices=("truth", "noisy", "chips"), default="chips",
        help="chips (default): the virtual MS5611, IST8310 and NEO-M8, read byte by byte by the "
        "firmware's drivers; noisy: the values with the noise and delay of thesis table 4.1; "
        "truth: the exact plant values",
    )  # fmt: skip
    sil.add_argument(
        "--noise-scale", type=_positive_float, default=1.0, metavar="X",
        help="multiply every noise amplitude (the thesis's doubled noise: 2)",
    )  # fmt: skip
    sil.add_argument(
        "--fc", default="virtual", metavar="FC",
        help="the flight controller: virtual (default: the virtual F411 behind a simulated "
        "115200-baud UART, over MSP), inline (the attitude cascade inside the loop, as the "
        "thesis's Simulink model), virtual-mavlink (the virtual F411 over MAVLink), "
        "betaflight-sitl (Betaflight's SITL build over UDP and MSP on TCP, in real time; see "
        "docs/betaflight-sitl.md), or msp:LINK / mavlink:LINK (an FC outside: a serial device "
        "or URL, e.g. msp:/dev/ttyACM0; a real-time bench run)",
    )  # fmt: skip
    sil.add_argument(
        "--fc-variant", default=None, metavar="BUILD", choices=_fc_builds(),
        help="--fc virtual / virtual-mavlink: the F411's firmware and sensors: "
        f"{', '.join(_fc_builds())} (default 4.5; master-sitl answers as a stock SITL: "
        "256 LSB/g, no battery sensor)",
    )  # fmt: skip
    sil.add_argument(
        "--firmware", choices=("python", "c"), default="python",
        help="the flight logic's tick: python (firmware_ref, default) or c (its C twin, "
        "firmware_ref/c, built with cffi as build-c does; the drivers, FC link and radio stay "
        "Python); the same run gives the same firmware_digest in both",
    )  # fmt: skip
    sil.add_argument(
        "--fc-pty", action="store_true",
        help="put the virtual F411 behind a real pseudo-terminal (its path is printed); the "
        "firmware opens it by path through pyserial",
    )  # fmt: skip
    sil.add_argument(
        "--fleet", type=_positive_int, metavar="N",
        help="fly N drones with the ground ESP32 on a simulated ESP-NOW air, in real time, for "
        "corequad-gs to command (its serial side is printed; see --serial, --key)",
    )  # fmt: skip
    sil.add_argument(
        "--serial", default=None, metavar="LINK",
        help="--fleet: the ground relay's USB serial: pty (default) or "
        "tcp-listen://127.0.0.1:PORT (for pyserial's socket://127.0.0.1:PORT)",
    )  # fmt: skip
    sil.add_argument(
        "--key", metavar="FILE", help="--fleet: the fleet key file (corequad-gs keygen)"
    )
    sil.add_argument(
        "--insecure", action="store_true",
        help="--fleet: run the drones with the published insecure key (no --key)",
    )  # fmt: skip
    sil.add_argument(
        "--air-loss", type=float, default=None, metavar="P",
        help="--fleet: the air's packet loss probability (default 0)",
    )  # fmt: skip
    sil.add_argument(
        "--workers", type=_positive_int, default=None, metavar="N",
        help="--fleet: processes that fly the drones, their airs joined over loopback UDP "
        f"(default: one per {DRONES_PER_PROCESS} drones, at most one per core)",
    )  # fmt: skip
    sil.add_argument(
        "--sitl-host", default=None, metavar="HOST",
        help="--fc betaflight-sitl: where SITL runs (default 127.0.0.1)",
    )  # fmt: skip
    sil.add_argument(
        "--sitl", metavar="PATH",
        help="--fc betaflight-sitl: start this SITL binary (obj/main/betaflight_SITL.elf), or "
        "build it first in this Betaflight source tree (make TARGET=SITL), provisioned for "
        "corequad, in a private network namespace with this run, and stop it after (see "
        "docs/betaflight-sitl.md)",
    )  # fmt: skip
    sil.add_argument(
        "--sitl-dir", metavar="DIR",
        help="--sitl: SITL's working directory, its eeprom.bin kept (default: a fresh one)",
    )  # fmt: skip
    sil.add_argument(
        "--record", metavar="LOG",
        help="write every byte that crosses the firmware's HAL to a cqlog (needs an FC over a "
        "UART); 'replay --rerun LOG' flies the firmware on it again",
    )  # fmt: skip
    sil.add_argument(
        "--fault", action="append", default=[], metavar="SPEC",
        help="inject a fault, e.g. gps:off@30, baro:stuck@20, baro:glitch=+5m@20, "
        "i2c:nack@12-12.5, uart:gps:garbage=0.01@0, fc:silent@40, motor3:out@25; repeatable",
    )  # fmt: skip
    sil.add_argument(
        "--realtime", action="store_true",
        help="pace the 1 kHz ticks against the wall clock and report the tick jitter",
    )  # fmt: skip
    sil.add_argument(
        "--speed", type=_positive_float, default=None, metavar="V",
        help="wall scenario: approach speed in m/s (default 2)",
    )  # fmt: skip
    sil.add_argument(
        "--contact-set", default="calibrated", metavar="NAME",
        help="contact parameters: thesis (table 4.6) or calibrated (default)",
    )  # fmt: skip
    sil.add_argument(
        "--contact-variant", choices=("equations", "thesis_listing"), default="equations",
        help="the contact model of the thesis's equations (default) or of its listing",
    )  # fmt: skip
    sil.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", type=_assignment,
        help="override a parameter: a firmware one (params.py), plant.<field> or "
        "contact.<field>; repeatable",
    )  # fmt: skip
    sil.add_argument("--plot", metavar="FILE.png", help="plot file (default sil-SCENARIO.png)")
    sil.add_argument("--no-plot", action="store_true", help="write no plot")
    sil.add_argument("--out", metavar="DIR", help="write series.csv, metrics.json, contacts.json")
    sil.add_argument("--json", action="store_true", help="print one JSON object of the metrics")
    sil.set_defaults(func=cmd_sil, parser=sil)

    _add_sweep(sub)
    _add_fit(sub)
    _add_report(sub)

    decode = sub.add_parser(
        "decode",
        help="decode a raw UBX/NMEA/MSP byte capture",
        description=(
            "Decode a raw byte capture (a u-center .ubx log, an NMEA text log, an MSP serial "
            "dump) and print one line per message; a summary of message counts and of every "
            "dropped-byte counter goes to stderr."
        ),
    )
    decode.add_argument("file", metavar="FILE", help="capture to read, or - for stdin")
    decode.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="auto",
        help="stream format (default: auto; gnss = UBX and NMEA interleaved)",
    )
    decode.add_argument("--json", action="store_true", help="one JSON object per line")
    decode.set_defaults(func=cmd_decode)

    vectors = sub.add_parser(
        "vectors",
        help="write golden vectors of the flight logic for a C port",
        description=(
            "Run every fixed-point algorithm of the flight logic (PID, filters, mixer, one "
            "1 kHz tick of the cascade, the fixed-point core) over seeded inputs and write "
            "their inputs and expected outputs as JSON, with a README of the format."
        ),
    )
    vectors.add_argument("--out", required=True, metavar="DIR", help="directory to write")
    vectors.add_argument(
        "--steps", type=_positive_int, default=3000, help="steps per algorithm (default 3000)"
    )
    vectors.add_argument("--seed", type=int, default=2026, help="input seed (default 2026)")
    vectors.set_defaults(func=cmd_vectors)

    build_c = sub.add_parser(
        "build-c",
        help="build the C twin of the flight logic and replay golden vectors through it",
        description=(
            "Compile firmware_ref/c (C99, warnings as errors) and bind it to Python with "
            "cffi, cached by a hash of the sources; print the module's path. With --vectors, "
            "replay the files of `corequad-sim vectors` through it (every family, the whole "
            "tick too) "
            "and name the first row and output that differ."
        ),
    )
    build_c.add_argument("--out", metavar="DIR", help="build directory (default build/ctwin)")
    build_c.add_argument("--vectors", metavar="DIR", help="replay the golden vectors in DIR")
    build_c.set_defaults(func=cmd_build_c)

    from sim_bridge.runs.record import SCENARIOS

    record = sub.add_parser(
        "record",
        help="record the sensor drivers against the virtual chips to a cqlog",
        description=(
            "Run the MS5611, IST8310 and NEO-M8 drivers against their virtual chips over a "
            "scripted flight (survey: the thesis' 10 m square, 70 s; hover: still at 2 m) "
            "and write every I2C transaction and UART read and write to a cqlog "
            "(docs/cqlog.md). A summary, with a digest of the drivers' outputs that "
            "'replay --rerun' reproduces, goes to stdout."
        ),
    )
    record.add_argument("--out", required=True, metavar="LOG", help="cqlog file to write")
    record.add_argument(
        "--scenario", choices=SCENARIOS, default="survey", help="truth trajectory (default survey)"
    )
    record.add_argument(
        "--seconds",
        type=_positive_float,
        metavar="S",
        help="simulated seconds to record (default: survey 70, hover 30)",
    )
    record.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed (default 0)")
    record.add_argument("--no-noise", action="store_true", help="turn every chip's noise off")
    record.set_defaults(func=cmd_record)

    replay = sub.add_parser(
        "replay",
        help="decode a cqlog chip by chip, or rerun our drivers on it",
        description=(
            "--decode (the default) reads the bus traffic of a cqlog passively, chip by chip "
            "(MS5611, IST8310, u-blox GNSS), whatever firmware produced it, and prints one "
            "line per measurement, with a summary of counts and errors on stderr. --rerun "
            "drives our drivers with the recorded reads and checks their writes against the "
            "log: it reports the first divergence (time, device, bytes) and exits 1 if there "
            "is one. --gps-raw decodes a raw receiver capture (u-center .ubx, NMEA text) "
            "instead of a cqlog."
        ),
    )
    replay.add_argument("log", nargs="?", metavar="LOG", help="cqlog file to replay")
    mode = replay.add_mutually_exclusive_group()
    mode.add_argument(
        "--decode",
        dest="mode",
        action="store_const",
        const="decode",
        help="passive decode, one line per measurement (the default)",
    )
    mode.add_argument(
        "--rerun",
        dest="mode",
        action="store_const",
        const="rerun",
        help="rerun the drivers on the log and report divergences",
    )
    replay.add_argument(
        "--json", action="store_true", help="one JSON object per line (--rerun: one report)"
    )
    replay.add_argument(
        "--gps-raw",
        metavar="FILE",
        help="decode a raw GNSS capture (UBX and/or NMEA bytes) instead of a LOG",
    )
    replay.set_defaults(func=cmd_replay, mode="decode", parser=replay)
    return parser


SCENARIO_NAMES = ("demo", "hover", "square", "wall", "freefall", "abort")
VARIANT_NAMES = ("equations", "thesis_listing")


def _speeds(text: str) -> list[float]:
    from sim_bridge.studies.sweep import parse_speeds

    try:
        return parse_speeds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _names(choices: Sequence[str], what: str):
    """An argparse type: a comma-separated list of names from ``choices``."""

    def parse(text: str) -> list[str]:
        names = [n.strip() for n in text.split(",")]
        for name in names:
            if name not in choices:
                raise argparse.ArgumentTypeError(
                    f"unknown {what} {name!r}; choose from {', '.join(choices)}"
                )
        if len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(f"{what} {text!r}: a name appears twice")
        return names

    return parse


def _contact_sets() -> tuple[str, ...]:
    from sim_bridge.world.contact import CONTACT_SETS

    return tuple(CONTACT_SETS)


def _cor_values(text: str) -> list[float]:
    values = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part.strip()!r} is not a number") from None
        if not 0.0 <= value <= 1.0:
            raise argparse.ArgumentTypeError(f"CoR {part.strip()} is outside 0..1")
        values.append(value)
    return values


def _fit_names(text: str) -> tuple[str, ...]:
    from sim_bridge.studies.fit import parse_fit

    try:
        return parse_fit(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_sweep(sub) -> None:
    bridge = sub.add_parser(
        "bridge",
        help="bridge the plant to an external flight controller",
        description="Bridges from the simulated plant to a flight controller outside this process.",
    )
    bridge_sub = bridge.add_subparsers(dest="bridge", metavar="BRIDGE", required=True)
    hil = bridge_sub.add_parser(
        "hil",
        help="MAVLink hardware-in-the-loop (PX4's HIL_SENSOR / HIL_ACTUATOR_CONTROLS)",
        description=(
            "The plant to a flight controller in MAVLink HIL mode: HIL_SENSOR at the sensor "
            "rate, HIL_GPS at 10 Hz, HIL_STATE_QUATERNION; the FC's HIL_ACTUATOR_CONTROLS "
            "drive the motors. --mavlink takes pymavlink connection strings: udpin:HOST:PORT, "
            "udpout:HOST:PORT, tcp:HOST:PORT, or a serial device with ,BAUD."
        ),
    )
    _add_hil_arguments(hil)
    hil.set_defaults(func=cmd_bridge_hil)

    sweep = sub.add_parser(
        "sweep",
        help="sweep a scenario parameter in parallel (sweep cor: CoR against impact speed)",
        description="Parameter sweeps of the SIL in parallel worker processes.",
    )
    what = sweep.add_subparsers(dest="quantity", metavar="QUANTITY", required=True)
    cor = what.add_parser(
        "cor",
        help="coefficient of restitution against impact speed (thesis fig. 4.12, 4.20)",
        description=(
            "Fly the wall scenario at every speed (and for every contact set and variant "
            "given) in parallel worker processes, print the impact metrics per run, write "
            "them as CSV (--csv) and plot the CoR against the measured impact speed with "
            "the thesis band 0.5-0.6 and the experimental 0.556. The results do not depend "
            "on the number of workers. A progress bar goes to stderr."
        ),
    )
    cor.add_argument(
        "--speeds", type=_speeds, default="0.5:5:0.5", metavar="START:STOP:STEP",
        help="approach speeds in m/s: START:STOP:STEP (STOP included) or V1,V2,... "
        "(default 0.5:5:0.5)",
    )  # fmt: skip
    cor.add_argument(
        "--workers", type=_positive_int, metavar="N",
        help="worker processes (default: one per core)",
    )  # fmt: skip
    cor.add_argument(
        "--contact-set", type=_names(_contact_sets(), "contact set"),
        default=["calibrated", "thesis"], metavar="NAME[,NAME]",
        help=f"contact parameter set(s): {', '.join(_contact_sets())} (default "
        "calibrated,thesis: the fitted set with table 4.6 as printed beside it)",
    )  # fmt: skip
    cor.add_argument(
        "--contact-variant", type=_names(VARIANT_NAMES, "contact variant"),
        default=["equations"], metavar="NAME[,NAME]",
        help="contact model variant(s): equations (default), thesis_listing",
    )  # fmt: skip
    cor.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed (default 0)")
    cor.add_argument(
        "--sensors", choices=("truth", "noisy"), default="noisy",
        help="exact plant values, or the noise and delay of thesis table 4.1 (default)",
    )  # fmt: skip
    cor.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", type=_assignment,
        help="override a parameter (as for sil); repeatable",
    )  # fmt: skip
    cor.add_argument("--csv", metavar="FILE", help="write the rows as CSV")
    cor.add_argument("--plot", metavar="FILE.png", help="plot file (default sweep-cor.png)")
    cor.add_argument("--no-plot", action="store_true", help="write no plot")
    cor.add_argument("--quiet", action="store_true", help="no progress bar")
    cor.set_defaults(func=cmd_sweep_cor)


def _add_hil_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``corequad-sim bridge hil`` (the defaults are ``HilOptions``'s)."""
    from sim_bridge.fc.hil import DEFAULT_BAUD, LINK_EVIDENCE, TICK_S
    from sim_bridge.world.scenarios import SCENARIOS

    parser.add_argument(
        "--mavlink",
        required=True,
        metavar="URL",
        help="pymavlink connection: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT (PX4 SITL connects to tcpin:127.0.0.1:4560), or a serial device "
        "/dev/ttyACM0[,BAUD] (HITL)",
    )
    parser.add_argument(
        "--baud", type=_positive_int, default=None, help=f"serial baud (default {DEFAULT_BAUD})"
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="wait for the FC's HIL_ACTUATOR_CONTROLS after each HIL_SENSOR before stepping",
    )
    parser.add_argument(
        "--duration",
        type=_positive_float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scenario's duration)",
    )
    parser.add_argument(
        "--scenario",
        default="hover",
        choices=sorted(SCENARIOS),
        help="the world (obstacles, parameters) to fly in; the FC flies (default hover)",
    )
    parser.add_argument("--sensor-hz", type=_positive_float, default=250.0, metavar="N")
    parser.add_argument("--gps-hz", type=_positive_float, default=10.0, metavar="N")
    parser.add_argument("--state-hz", type=_positive_float, default=50.0, metavar="N")
    parser.add_argument(
        "--dt", type=_positive_float, default=TICK_S, metavar="S", help="plant step (1 ms)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--noise-scale",
        type=_non_negative_float,
        default=1.0,
        metavar="K",
        help="sensor noise × K (thesis table 4.1 at 1; 0 = exact values)",
    )
    parser.add_argument(
        "--link-timeout",
        type=_non_negative_float,
        default=3.0,
        metavar="S",
        help="link lost after S s without proof of life (0 = never)",
    )
    parser.add_argument(
        "--link-evidence",
        choices=LINK_EVIDENCE,
        default="any",
        help="what proves the FC alive: any of its messages, or heartbeats only",
    )
    parser.add_argument("--lockstep-timeout", type=_positive_float, default=1.0, metavar="S")
    parser.add_argument(
        "--realtime",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="pace against the wall clock (default: yes unless --lockstep)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def cmd_bridge_hil(args: argparse.Namespace) -> int:
    from dataclasses import fields

    from sim_bridge.runs.hil import HilOptions, run_hil

    return run_hil(HilOptions(**{f.name: getattr(args, f.name) for f in fields(HilOptions)}))


def _add_fit(sub) -> None:
    fit = sub.add_parser(
        "fit",
        help="identify model parameters from measurements (fit contact: D, K, n from a CoR)",
        description="Identify model parameters from measurements.",
    )
    what = fit.add_subparsers(dest="model", metavar="MODEL", required=True)
    contact = what.add_parser(
        "contact",
        help="fit the contact damping D (optionally K, n) to a measured CoR",
        description=(
            "Identify the contact parameters by least squares (scipy.optimize.least_squares "
            "with bounds): fit D (optionally K and n) so that the model's CoR matches the "
            "measured one at each speed. --on level (the default) takes the CoR of a level, "
            "head-on impact of the plant into the wall (yaw 0, hover thrust on every motor, "
            "gravity, no controller, no sensors): the bumper's own parameters, as the "
            "experiment measured them. --on wall flies the wall scenario with the controller "
            "active instead, approach pitch and all (the earlier fit). Prints the fitted "
            "values with a σ from the Jacobian at the optimum, per speed the residual, the "
            "deepest bumper penetration, the peak force and dCoR/dθ, and the values fitted "
            "to the --compare-cor targets; with --write stores the result as the calibrated "
            "contact set. With --on level, CoR alone determines only D·K^(-1/(n+1)): "
            "fitting D,K shows a correlation of ±1. One line per evaluation goes to stderr."
        ),
    )
    contact.add_argument(
        "--on", choices=("level", "wall"), default="level",
        help="what the model's CoR comes from: a level head-on impact of the plant "
        "(default) or the flown wall scenario with the controller (--sensors, --seed and "
        "--workers apply only to it)",
    )  # fmt: skip
    contact.add_argument(
        "--cor", type=_cor_values, required=True, metavar="COR[,COR...]",
        help="measured CoR: one value for every speed (MiniCoRe: 0.556) or one per speed",
    )  # fmt: skip
    contact.add_argument(
        "--speeds", type=_speeds, default="2:5:0.5", metavar="START:STOP:STEP",
        help="impact (--on level) or approach (--on wall) speeds in m/s, START:STOP:STEP or "
        "V1,V2,... (default 2:5:0.5)",
    )  # fmt: skip
    contact.add_argument(
        "--compare-cor", type=_cor_values, default=[0.5, 0.6], metavar="COR[,COR...]",
        help="other measured CoR values to report the fitted parameters for, the fit's "
        "sensitivity to its target (default 0.5,0.6; refitted with --on level, linearised "
        "with --on wall)",
    )  # fmt: skip
    contact.add_argument(
        "--fit", type=_fit_names, default=("D",), metavar="D|D,K|D,K,n",
        help="parameters to fit (default D); the others come from --contact-set. CoR "
        "values alone cannot separate D from K (level impacts: only D·K^(-1/(n+1)) counts)",
    )  # fmt: skip
    contact.add_argument(
        "--contact-set", choices=_contact_sets(), default="thesis", metavar="NAME",
        help="the set giving the fixed parameters and the start values (default thesis)",
    )  # fmt: skip
    contact.add_argument(
        "--contact-variant", choices=VARIANT_NAMES, default="equations",
        help="contact model variant (default equations)",
    )  # fmt: skip
    contact.add_argument(
        "--sensors", choices=("truth", "noisy"), default="noisy",
        help="sensors of the wall runs (--on wall; default noisy, with a fixed --seed)",
    )  # fmt: skip
    contact.add_argument(
        "--seed", type=int, default=0, metavar="N",
        help="noise seed of the wall runs (--on wall; default 0)",
    )  # fmt: skip
    contact.add_argument(
        "--workers", type=_positive_int, metavar="N",
        help="worker processes of the wall runs (--on wall; default: one per core)",
    )  # fmt: skip
    contact.add_argument(
        "--write", nargs="?", const="", metavar="FILE",
        help="store the result as the calibrated set (the package's contact_calibrated.json, "
        "or FILE)",
    )  # fmt: skip
    contact.add_argument("--json", action="store_true", help="print the fit record as JSON")
    contact.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    contact.set_defaults(func=cmd_fit_contact, parser=contact)


def _add_report(sub) -> None:
    report = sub.add_parser(
        "report",
        help="regenerate a results page (report thesis: docs/results.md)",
        description="Regenerate a results page from the runs it reports.",
    )
    what = report.add_subparsers(dest="page", metavar="PAGE", required=True)
    thesis = what.add_parser(
        "thesis",
        help="the thesis reproduction page, docs/results.md, and its figures",
        description=(
            "Fly every configuration the thesis reproduction page reports (the square with "
            "its noise, seed and departure variants; the wall at 2 and 9 m/s; the CoR sweep "
            "over 0.5-5 m/s for the calibrated set, table 4.6 as printed, the listing variant "
            "and the drag-free plant), each with every setting pinned, in worker processes; "
            "run the level contact fit, the stiff-solver reference and the rigid-body energy "
            "check; write the page with the commit it was made at and its figures (img/ "
            "beside it), and print it. About 5 minutes on 2 cores; --quick flies a reduced "
            "set with the same structure in well under a minute."
        ),
    )
    thesis.add_argument(
        "--out", type=Path, default=Path("docs/results.md"),
        help="the page to write (default docs/results.md; its figures in img/ beside it)",
    )  # fmt: skip
    thesis.add_argument(
        "--quick", action="store_true",
        help="a reduced set of runs (short square, two wall speeds), no figures",
    )  # fmt: skip
    thesis.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes (default: one per core)")  # fmt: skip
    thesis.add_argument("--quiet", action="store_true", help="no progress bar")
    thesis.set_defaults(func=cmd_report_thesis, parser=thesis)


def cmd_report_thesis(args: argparse.Namespace) -> int:
    from sim_bridge.studies.report import thesis_report

    command = "corequad-sim report thesis" + (" --quick" if args.quick else "")
    if args.out != Path("docs/results.md"):
        command += f" --out {args.out}"
    page = thesis_report(args.out, quick=args.quick, workers=args.workers, command=command,
                         progress=not args.quiet)  # fmt: skip
    sys.stdout.write(page)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def cmd_sweep_cor(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim_bridge.studies.sweep import sweep_cor, sweep_failures, sweep_report, write_csv

    try:
        rows = sweep_cor(
            args.speeds,
            contact_sets=args.contact_set,
            contact_variants=args.contact_variant,
            seed=args.seed,
            sensors=args.sensors,
            overrides=dict(args.set),
            workers=args.workers,
            progress=not args.quiet,
        )
    except ValueError as exc:
        raise JobError(str(exc)) from None
    written = []
    try:
        if args.csv:
            write_csv(rows, Path(args.csv))
            written.append(args.csv)
        if not args.no_plot:
            from sim_bridge.studies.plots import plot_sweep

            written.append(plot_sweep(rows, Path(args.plot or "sweep-cor.png")))
    except OSError as exc:
        raise JobError(f"cannot write: {exc}") from None
    print("\n".join(sweep_report(rows)))
    for path in written:
        print(f"wrote {path}")
    failed = sweep_failures(rows)
    if failed:
        raise JobError(failed)
    return 0


def cmd_fit_contact(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim_bridge.studies.fit import FitError, format_report, stderr_log, write_calibrated
    from sim_bridge.studies.fit import fit_contact as run_fit

    cor = args.cor[0] if len(args.cor) == 1 else args.cor
    if len(args.cor) not in (1, len(args.speeds)):
        args.parser.error(f"--cor: {len(args.cor)} values for {len(args.speeds)} speeds")
    try:
        result = run_fit(
            cor,
            args.speeds,
            fit=args.fit,
            base_set=args.contact_set,
            variant=args.contact_variant,
            sensors=args.sensors,
            seed=args.seed,
            workers=args.workers,
            log=None if args.quiet else stderr_log,
            on=args.on,
            compare=args.compare_cor,
        )
    except FitError as exc:
        raise JobError(str(exc)) from None
    command = " ".join([PROG, *sys.argv[1:]]) if sys.argv[1:2] == ["fit"] else ""
    path = None
    if args.write is not None:
        try:
            path = write_calibrated(result, Path(args.write) if args.write else None, command)
        except OSError as exc:
            raise JobError(f"cannot write the calibrated set: {exc}") from None
    if args.json:
        print(json.dumps(result.to_json(command), separators=(",", ":")))
    else:
        print("\n".join(format_report(result)))
        if path is not None:
            print(f"wrote {path} (the calibrated contact set)")
    return 0


def _assignment(text: str) -> tuple[str, object]:
    name, sep, raw = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return name.strip(), value


def _fc_builds() -> tuple[str, ...]:
    from sim_bridge.fc.virtual_f411 import BUILDS

    return tuple(BUILDS)


def _check_sil_options(args: argparse.Namespace) -> None:
    """Refuse options that would do nothing here (exit 2)."""
    error = args.parser.error
    fleet_only = [name for name, v in (("--serial", args.serial), ("--key", args.key),
                  ("--insecure", args.insecure or None), ("--air-loss", args.air_loss),
                  ("--workers", args.workers))
                  if v is not None]  # fmt: skip
    if args.fleet is None and fleet_only:
        error(f"{fleet_only[0]} applies to --fleet N only")
    if args.speed is not None and args.scenario != "wall":
        error(f"--speed applies to the wall scenario only, not {args.scenario}")
    for name, value in (("--sitl-host", args.sitl_host), ("--sitl", args.sitl)):
        if value is not None and args.fc != "betaflight-sitl":
            error(f"{name} applies to --fc betaflight-sitl only")
    if args.sitl_dir is not None and args.sitl is None:
        error("--sitl-dir applies to --sitl PATH only")
    if args.sitl is not None and args.sitl_host not in (None, "127.0.0.1"):
        error("--sitl starts SITL here: --sitl-host must be 127.0.0.1")
    if args.fc_pty and args.fc != "virtual":
        error("--fc-pty applies to --fc virtual only")
    if args.fc_variant is not None and args.fc not in ("virtual", "virtual-mavlink"):
        error("--fc-variant applies to --fc virtual and virtual-mavlink only")
    if args.fleet is not None:
        lockstep = [name for name, v in (("--record", args.record), ("--out", args.out),
                    ("--fault", args.fault or None), ("--plot", args.plot))
                    if v is not None]  # fmt: skip
        if lockstep:
            error(f"{lockstep[0]} does not apply to --fleet N")


def _writable(path: str, what: str) -> None:
    """A file can be written at ``path`` (its folder exists and takes files), or JobError
    now, before a flight whose result it would lose."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise JobError(f"cannot write {what} {path}: no folder {folder}")
    if not os.access(folder, os.W_OK):
        raise JobError(f"cannot write {what} {path}: {folder} is not writable")


def cmd_sil(args: argparse.Namespace) -> int:
    _check_sil_options(args)
    if args.fleet is not None:
        return _sil_fleet(args)
    if args.sitl is not None:
        return _sil_with_sitl(args)
    return _sil(args)


def _sil_with_sitl(args: argparse.Namespace) -> int:
    """``--sitl PATH``: this run again inside a private network, with SITL started there."""
    from sim_bridge.runs import sitl

    try:
        if os.environ.get(sitl.IN_NAMESPACE_ENV) != "1":
            argv = list(args.argv)
            if sitl.is_source_tree(args.sitl):  # a Betaflight tree: build SITL in it first
                print(f"building SITL in {args.sitl} (make TARGET=SITL)…", flush=True)
                binary = str(sitl.build(args.sitl))
                argv = _with_option(argv, "--sitl", binary)
            return sitl.reexec_in_private_network(argv)
        with sitl.running_sitl(args.sitl, args.sitl_dir):
            return _sil(args)
    except sitl.SitlError as exc:
        raise JobError(str(exc)) from None


def _with_option(argv: list[str], option: str, value: str) -> list[str]:
    """``argv`` with ``option``'s value replaced (``--opt VALUE`` or ``--opt=VALUE``)."""
    out = list(argv)
    for i, arg in enumerate(out):
        if arg == option and i + 1 < len(out):
            out[i + 1] = value
        elif arg.startswith(option + "="):
            out[i] = f"{option}={value}"
    return out


def _sil(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim_bridge.runs.sil import SilConfig, run

    plot = None if args.no_plot else args.plot or f"sil-{args.scenario}.png"
    for path, what in ((plot, "the plot"), (args.record, "the log")):
        if path is not None:
            _writable(path, what)
    config = SilConfig(
        scenario=args.scenario,
        seed=args.seed,
        duration_s=args.duration,
        sensors=args.sensors,
        fc=args.fc,
        speed=2.0 if args.speed is None else args.speed,
        noise_scale=args.noise_scale,
        overrides=dict(args.set),
        contact_set=args.contact_set,
        contact_variant=args.contact_variant,
        record=args.record,
        faults=list(args.fault),
        realtime=args.realtime,
        fc_pty=args.fc_pty,
        fc_variant=args.fc_variant or "4.5",
        firmware=args.firmware,
        sitl_host=args.sitl_host or "127.0.0.1",
        announce=lambda line: print(line, file=sys.stderr, flush=True),
    )
    try:
        result = run(config)
    except (ArithmeticError, ValueError) as exc:
        if isinstance(exc, ArithmeticError) or str(exc) == "math domain error":
            raise JobError(
                f"the simulation diverged ({type(exc).__name__}: {exc}): the plant's state "
                "ran away, typically after the drone lost control and tumbled"
            ) from None
        raise JobError(str(exc)) from None
    except OSError as exc:  # a link that cannot be opened, a log that cannot be written
        raise JobError(str(exc)) from None
    written = []
    try:
        if plot is not None:
            from sim_bridge.studies.plots import plot_run

            written.append(plot_run(result, Path(plot)))
        if args.out:
            written += result.write(Path(args.out))
    except OSError as exc:
        raise JobError(f"cannot write: {exc}") from None
    if args.json:
        print(json.dumps(result.to_json(), separators=(",", ":")))
    else:
        print("\n".join(result.report_lines()))
        if args.record:
            written.append(Path(args.record))
        for path in written:
            print(f"wrote {path}")
    if result.interrupted:
        print(f"{PROG}: interrupted at {result.metrics['sim_time_s']} s", file=sys.stderr)
        return 130
    if result.failure is not None:
        raise JobError(result.failure)
    return 0


def _sil_fleet(args: argparse.Namespace) -> int:
    """``sil --fleet N``: the simulated fleet in real time until Ctrl-C or --duration."""
    from protocol.fleet import parse_key_file
    from sim_bridge.runs.fleet import FleetConfig, FleetSil

    if (args.key is None) == (not args.insecure):
        raise JobError("--fleet needs the fleet key: --key FILE (corequad-gs keygen), or "
                       "--insecure on both the simulator and corequad-gs")  # fmt: skip
    key = None
    if args.key is not None:
        try:
            with open(args.key, encoding="utf-8") as f:
                key = parse_key_file(f.read())
        except (OSError, ValueError) as exc:
            raise JobError(f"fleet key {args.key}: {exc}") from None
    air_loss = 0.0 if args.air_loss is None else args.air_loss
    if not 0.0 <= air_loss <= 1.0:
        raise JobError(f"--air-loss {air_loss}: a probability in [0, 1]")
    # the scenario gives the shared world its obstacles (demo, wall: the wall at X = 10 m)
    workers = args.workers or default_workers(args.fleet)
    config = FleetConfig(drones=args.fleet, seed=args.seed, serial=args.serial or "pty",
                         key=key, loss=air_loss, overrides=dict(args.set),
                         world=args.scenario, workers=workers)  # fmt: skip
    try:
        sim = FleetSil(config, announce=lambda line: print(line, flush=True))
    except (OSError, ValueError) as exc:
        raise JobError(str(exc)) from None
    where = f" in {workers} processes" if workers > 1 else ""
    print(f"{args.fleet} drones on the ground, ids 1..{args.fleet}, paced to real time{where} "
          "(a warning says so while this machine falls behind); Ctrl-C ends",
          flush=True)  # fmt: skip
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    print("\n".join(sim.report_lines()))
    return 0


DRONES_PER_PROCESS = 6
"""A fleet SIL process's share by default: two processes of 6 kept 12 drones in real time on
this project's 2-core machine, one process fewer than 8 (docs/benchmarks.md,
``bench/fleet.py --realtime``)."""


def default_workers(drones: int) -> int:
    """One process per :data:`DRONES_PER_PROCESS` drones, at most one per core."""
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(cores or 1, -(-drones // DRONES_PER_PROCESS)))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not at least 1")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text} is not a positive number")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text} is not a number >= 0")
    return value


class JobError(Exception):
    """A job failed for a reason the user can act on; printed as one line, exit 1."""


def cmd_decode(args: argparse.Namespace) -> int:
    from sim_bridge.logs.capture import decode_capture

    if args.file == "-":
        stream = sys.stdin.buffer
    else:
        try:
            stream = open(args.file, "rb")  # noqa: SIM115 - closed in the finally below
        except OSError as exc:
            raise JobError(f"cannot read {args.file}: {exc.strerror or exc}") from None
    try:
        summary = decode_capture(stream, args.protocol, sys.stdout, args.json)
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            raise
        raise JobError(f"cannot read {args.file}: {exc.strerror or exc}") from None
    finally:
        if stream is not sys.stdin.buffer:
            stream.close()
    sys.stderr.write("\n".join(summary) + "\n")
    return 0


def cmd_vectors(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sim_bridge.studies.vectors import write_vectors

    try:
        paths = write_vectors(Path(args.out), args.steps, args.seed)
    except OSError as exc:
        raise JobError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    for path in paths:
        print(path)
    return 0


def cmd_build_c(args: argparse.Namespace) -> int:
    from sim_bridge.studies import ctwin

    try:
        twin = ctwin.build(None if args.out is None else Path(args.out))
    except ctwin.CBuildError as exc:
        raise JobError(str(exc)) from None
    except OSError as exc:
        raise JobError(f"cannot build in {args.out or 'build/ctwin'}: {exc}") from None
    print(twin.__file__)
    if args.vectors is None:
        return 0
    try:
        results = ctwin.replay_dir(Path(args.vectors), twin)
    except (OSError, ValueError, KeyError) as exc:
        raise JobError(f"cannot replay {args.vectors}: {exc}") from None
    for family, (rows, mismatch) in results.items():
        what = f"{rows} rows bit-exact" if mismatch is None else mismatch.detail
        print(f"{family}.json: {what}")
    failed = [family for family, (_, mismatch) in results.items() if mismatch is not None]
    if failed:
        raise JobError(f"the C twin differs from the vectors of: {', '.join(failed)}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from sim_bridge.runs.record import record, record_report

    try:
        result = record(
            args.out,
            scenario=args.scenario,
            seconds=args.seconds,
            seed=args.seed,
            noise=not args.no_noise,
        )
    except OSError as exc:
        raise JobError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise JobError(str(exc)) from None
    print("\n".join(record_report(result, args.out, args.seed, not args.no_noise)))
    return 0


def _open_binary(path: str, what: str):
    try:
        return open(path, "rb")
    except OSError as exc:
        raise JobError(f"cannot read {what} {path}: {exc.strerror or exc}") from None


def cmd_replay(args: argparse.Namespace) -> int:
    if args.gps_raw is not None:
        if args.log is not None:
            args.parser.error("give a LOG or --gps-raw FILE, not both")
        if args.mode == "rerun":
            args.parser.error("--rerun needs a cqlog LOG; --gps-raw decodes a raw capture only")
        return _replay_gps_raw(args)
    if args.log is None:
        args.parser.error("a LOG (or --gps-raw FILE) is required")
    if args.mode == "rerun":
        return _replay_rerun(args)
    return _replay_decode(args)


def _replay_decode(args: argparse.Namespace) -> int:
    from sim_bridge.logs.decode import decode_log_to

    stream = _open_binary(args.log, "log")
    try:
        summary = decode_log_to(stream, sys.stdout, args.json)
    except ValueError as exc:  # CqlogError: a bad header or a corrupt line
        raise JobError(str(exc)) from None
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            raise
        raise JobError(f"cannot read log {args.log}: {exc.strerror or exc}") from None
    finally:
        stream.close()
    sys.stderr.write("\n".join(summary) + "\n")
    return 0


def _replay_rerun(args: argparse.Namespace) -> int:
    import json

    from sim_bridge.logs.rerun import is_sil_log, rerun, rerun_report, rerun_sil, sil_rerun_report

    try:
        if is_sil_log(args.log):  # the whole firmware on a SIL flight
            result = rerun_sil(args.log)
            report = sil_rerun_report
        else:  # the drivers on a sensor recording
            result = rerun(args.log)
            report = rerun_report
    except ValueError as exc:  # CqlogError, or parameters in the header that do not check
        raise JobError(str(exc)) from None
    except OSError as exc:
        raise JobError(f"cannot read log {args.log}: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"log": args.log, **result.to_dict()}, separators=(",", ":")))
    else:
        print("\n".join(report(result, args.log)))
    return 0 if result.ok else 1


def _replay_gps_raw(args: argparse.Namespace) -> int:
    from sim_bridge.logs.decode import decode_gps_raw_to

    stream = _open_binary(args.gps_raw, "capture")
    try:
        summary = decode_gps_raw_to(stream, sys.stdout, args.json)
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            raise
        raise JobError(f"cannot read capture {args.gps_raw}: {exc.strerror or exc}") from None
    finally:
        stream.close()
    sys.stderr.write("\n".join(summary) + "\n")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # a job may run itself again
    try:
        return args.func(args)
    except JobError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # The reader went away (e.g. `| head`): not an error. Point stdout at /dev/null so
        # the interpreter's final flush does not complain either.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
