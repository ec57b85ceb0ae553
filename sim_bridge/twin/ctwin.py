"""The C twin of the flight logic (``firmware_ref/c/``): build it, load it, replay vectors.

:func:`build` compiles the C99 sources with the strict flags of :data:`CFLAGS` (each file on
its own, warnings as errors) and binds them to Python with cffi in API (out-of-line) mode:
the glue is generated from :data:`CDEF`, compiled by the same compiler and linked with the
objects; cffi checks every declared struct layout against the headers when it loads. The
module is cached in a directory named by a hash of everything that goes into it (sources,
declarations, flags, compiler, Python ABI), so a second build with nothing changed is a
load. ``corequad-sim build-c`` runs it.

:func:`replay` feeds a golden-vector file of ``corequad-sim vectors``
(:mod:`sim_bridge.studies.vectors`) through the C build, row by row, and reports the first
output that differs. Every family is replayable (:data:`FAMILIES`), ``tick`` too: the
whole 1 kHz tick (``firmware.c``) with the commander calls of its ``commands``
(:func:`command_q16`).

This is tooling, not flight logic: it lives here rather than in ``firmware_ref`` because it
runs a compiler and writes files, which the firmware never does.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shlex
import shutil
import struct
import subprocess
import sysconfig
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import cffi
from cffi import FFI

import firmware_ref
from firmware_ref import commander as cmd
from firmware_ref import estimation as est
from firmware_ref.control import (
    AltitudeController,
    AttitudeController,
    Pid,
    PositionController,
    RateController,
)

__all__ = [
    "CDEF",
    "CFLAGS",
    "C_DIR",
    "FAMILIES",
    "SOURCES",
    "CBuildError",
    "Mismatch",
    "build",
    "command_q16",
    "compiler",
    "config_fields",
    "config_of",
    "default_build_dir",
    "new_config",
    "new_firmware",
    "replay",
    "replay_dir",
]

C_DIR = Path(firmware_ref.__file__).resolve().parent / "c"
#: The twin's modules: ``<module>.c``, ``.h`` and ``.cdef`` each (add a module here)
MODULES = (
    "fixed",
    "control",
    "estimation",
    "mixer",
    "madgwick",
    "impact",
    "ms5611",
    "scheduler",
    "units",
    "commander",
    "firmware",
)
SOURCES = tuple(f"{m}.c" for m in MODULES)
MODULE = "_corequad_ctwin"

#: The flags every source is compiled with: C99, warning-free, and float code that is
#: exactly the reference's float32 (no fused multiply-add; ``madgwick.c`` checks that float
#: is evaluated in float).
CFLAGS = (
    "-std=c99",
    "-O2",
    "-Wall",
    "-Wextra",
    "-Wconversion",
    "-Wpedantic",
    "-Werror",
    "-ffp-contract=off",
    "-fPIC",
)

#: The C API as cffi sees it: each module's ``<module>.cdef`` beside its header (the
#: header's declarations without the macros), in the order of MODULES.
CDEF = "\n".join((C_DIR / f"{m}.cdef").read_text() for m in MODULES)

_HEADERS = tuple(f"{m}.h" for m in MODULES)


class CBuildError(RuntimeError):
    """The C twin could not be built: no compiler, or a source did not compile cleanly."""


def compiler() -> str | None:
    """The C compiler the build uses, as a resolved path: ``$CC`` when it is set (None if
    that is not found), else the one Python was built with, else ``cc``; None when there
    is none on this machine."""
    if "CC" in os.environ:  # the user's choice, or nothing
        words = shlex.split(os.environ["CC"])
        return shutil.which(words[0]) if words else None
    for name in (sysconfig.get_config_var("CC") or "", "cc"):
        words = shlex.split(name)
        if words and (path := shutil.which(words[0])):
            return path
    return None


def default_build_dir() -> Path:
    """Where builds are cached: ``$CQ_CTWIN_DIR``, else ``build/ctwin`` of the source
    checkout the package runs from, else the user's cache directory."""
    if env := os.environ.get("CQ_CTWIN_DIR"):
        return Path(env)
    root = C_DIR.parents[1]
    if (root / "pyproject.toml").is_file() and os.access(root, os.W_OK):
        return root / "build" / "ctwin"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "corequad" / "ctwin"


def _cc_version(cc: str) -> str:
    out = subprocess.run([cc, "--version"], capture_output=True, text=True, check=False)
    return out.stdout.splitlines()[0] if out.stdout else cc


def _key(cc: str, flags: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for path in sorted([*C_DIR.glob("*.c"), *C_DIR.glob("*.h"), *C_DIR.glob("*.cdef")]):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    for part in (CDEF, " ".join(flags), cc, _cc_version(cc), cffi.__version__):
        h.update(part.encode() + b"\0")
    h.update(str(sysconfig.get_config_var("EXT_SUFFIX")).encode())
    return h.hexdigest()[:20]


_LOADED: dict[Path, ModuleType] = {}


def _load(path: Path) -> ModuleType:
    if path not in _LOADED:
        spec = importlib.util.spec_from_file_location(MODULE, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _LOADED[path] = module
    return _LOADED[path]


def _run(cmd: list[str]) -> None:
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        detail = (out.stderr or out.stdout).strip().splitlines()
        first = next((line for line in detail if "error" in line), detail[0] if detail else "")
        raise CBuildError(f"{shlex.join(cmd)} failed: {first}")


def build(out_dir: Path | None = None, extra_cflags: Sequence[str] = ()) -> ModuleType:
    """The compiled C twin, a cffi module with ``ffi`` and ``lib``: built into a directory
    under ``out_dir`` (:func:`default_build_dir` if None) named by a hash of its inputs, or
    loaded from there when that build exists. ``extra_cflags`` follow :data:`CFLAGS` for
    the sources (and are linked with: e.g. a sanitizer). Raises :class:`CBuildError`
    without a compiler or when a source does not compile warning-free."""
    cc = compiler()
    if cc is None:
        raise CBuildError("no C compiler: set CC, or install gcc (the C twin needs one)")
    out_dir = Path(default_build_dir() if out_dir is None else out_dir)
    flags = (*CFLAGS, *extra_cflags)
    target = out_dir / _key(cc, flags) / (MODULE + str(sysconfig.get_config_var("EXT_SUFFIX")))
    if not target.exists():
        out_dir.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=".build-", dir=out_dir))
        try:
            _compile(cc, flags, work, target)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return _load(target)


def _compile(cc: str, flags: tuple[str, ...], work: Path, target: Path) -> None:
    objects = []
    for name in SOURCES:
        obj = work / (Path(name).stem + ".o")
        _run([cc, *flags, "-c", str(C_DIR / name), "-o", str(obj)])
        objects.append(str(obj))
    ffi = FFI()
    ffi.cdef(CDEF)
    ffi.set_source(
        MODULE,
        "".join(f'#include "{h}"\n' for h in _HEADERS),
        include_dirs=[str(C_DIR)],
        extra_objects=objects,
        extra_compile_args=["-std=c99"],
        extra_link_args=list(flags[len(CFLAGS) :]),
        libraries=["m"],
    )
    try:
        built = Path(ffi.compile(tmpdir=str(work), verbose=False))
    except Exception as exc:  # cffi wraps the compiler's failure in setuptools' types
        raise CBuildError(f"cffi could not build the C twin: {exc}") from None
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(built, target)  # atomic: a concurrent build finds a whole module or none


def new_config(twin: ModuleType, ctype: str, values: dict[str, Any]) -> Any:
    """A new ``ctype`` struct (e.g. ``"cq_pid_config_t"``) with its fields set by name:
    the names of the Python attributes, as the classes and the vectors' ``config`` hold
    them (a name the struct does not have raises ``KeyError``)."""
    ptr = twin.ffi.new(ctype + " *")
    fields = {name for name, _ in twin.ffi.typeof(ptr).item.fields}
    for name, value in values.items():
        if name not in fields:
            raise KeyError(f"{ctype} has no field {name!r}")
        setattr(ptr, name, value)
    return ptr


def _attrs(obj: Any, names: tuple[str, ...]) -> dict[str, Any]:
    return {name.lstrip("_"): getattr(obj, name) for name in names}


def _pid_fields(pid: Pid) -> dict[str, int]:
    return _attrs(pid, ("kp", "kd", "kd_dt", "ki_dt", "out_limit", "integ_limit", "d_alpha"))


def _axes(c: AttitudeController | RateController) -> dict[str, Any]:
    return {"roll": _pid_fields(c.roll), "pitch": _pid_fields(c.pitch), "yaw": _pid_fields(c.yaw)}


def config_fields(obj: Any) -> tuple[str, dict[str, Any]]:
    """The C config struct of a Python controller or estimator and its fields: the set-up
    integers the object derived from its float parameters, which the C init takes as they
    are (the Madgwick filters' float32 beta, dt and declination, as float). Raises
    ``TypeError`` for a class without a C twin."""
    if (tick_part := _tick_part_fields(obj)) is not None:
        return tick_part
    if isinstance(obj, Pid):
        return "cq_pid_config_t", _pid_fields(obj)
    if isinstance(obj, AltitudeController):
        return "cq_altitude_ctl_config_t", {
            "pid": _pid_fields(obj.pid),
            **_attrs(obj, ("hover", "throttle_min", "throttle_max")),
        }
    if isinstance(obj, PositionController):
        return "cq_position_ctl_config_t", {
            "x": _pid_fields(obj.pid_x),
            "y": _pid_fields(obj.pid_y),
            "tilt_max": obj.tilt_max,
        }
    if isinstance(obj, AttitudeController | RateController):
        return "cq_axes_ctl_config_t", _axes(obj)
    if isinstance(obj, est.ComplementaryAttitude):
        return "cq_comp_attitude_config_t", _attrs(obj, ("_dt32", "_k32", "_small"))
    if isinstance(obj, est.HeadingFilter):
        return "cq_heading_config_t", _attrs(obj, ("_dt32", "_k32", "_decl"))
    if isinstance(obj, est.ComplementaryAHRS):
        return "cq_comp_ahrs_config_t", {
            "attitude": config_fields(obj.attitude)[1],
            "heading": config_fields(obj.heading)[1],
        }
    if isinstance(obj, est.AltitudeFilter):
        names = ("_dt32", "_kp32", "_kv32", "_boost32", "_max_steps")
        return "cq_altitude_filter_config_t", _attrs(obj, names)
    if isinstance(obj, est.PositionAxis):
        names = ("_dt32", "_kp32", "_kv32", "_kvv32", "_delay", "_max_steps")
        return "cq_position_axis_config_t", _attrs(obj, names)
    if isinstance(obj, est.HorizontalFilter):
        return config_fields(obj.north)
    if isinstance(obj, est.LowPass):
        return "cq_lowpass_config_t", {"k32": obj.coefficient}
    if isinstance(obj, est.MadgwickAHRS):
        f = obj.filter
        return "cq_madgwick_ahrs_config_t", {
            "beta": float(f.beta),
            "dt": float(f.dt),
            "decl": float(obj._decl),
        }
    if isinstance(obj, cmd.Commander):
        return "cq_commander_config_t", _commander_fields(obj)
    raise TypeError(f"no C twin for {type(obj).__name__}")


def config_of(twin: ModuleType, obj: Any) -> Any:
    """A new C config struct (a cffi pointer) filled from a Python controller or estimator
    (:func:`config_fields`), for the matching ``cq_*_init``."""
    ctype, fields = config_fields(obj)
    return twin.ffi.new(ctype + " *", fields)


# -- replay of the golden vectors ---------------------------------------------------------------


@dataclass(frozen=True)
class Mismatch:
    """The first row where the C build's output differs from a golden file."""

    family: str
    row: int
    output: str
    expected: Any
    got: Any
    inputs: list

    @property
    def detail(self) -> str:
        """Where and what, without the family: row, output, both values, the row's inputs."""
        return (
            f"row {self.row}, output {self.output!r}: expected {self.expected!r}, "
            f"C gave {self.got!r} (inputs {self.inputs!r})"
        )

    def __str__(self) -> str:
        return f"{self.family}: {self.detail}"


def _f32(hex8: str) -> float:
    return struct.unpack(">f", bytes.fromhex(hex8))[0]


def _hex32(x: float) -> str:
    return struct.pack(">f", x).hex()


Stepper = Callable[[list], list]


def _fixed(c: ModuleType, config: dict) -> Stepper:
    lib = c.lib
    ops = {
        op: getattr(lib, "fx_" + op)
        for op in ("add", "sub", "mul", "div", "muldiv", "sin", "cos", "atan2", "asin", "sqrt")
    }
    ops["wrap_pi"] = lib.fx_wrap_pi
    return lambda row: [ops[row[0]](*row[1:])]


def _pid(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    cfg = new_config(c, "cq_pid_config_t", config)
    pid = ffi.new("cq_pid_t *")
    lib.cq_pid_init(pid, cfg)

    def step(row: list) -> list:
        sp, meas, rate = row
        out = lib.cq_pid_update(pid, sp, meas, rate is not None, rate or 0, 0)
        return [out, pid.integ, pid.d]

    return step


def _complementary(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    config = dict(config)
    cos_min = config.pop("cos_min", None)
    if cos_min is not None and cos_min != 4096:
        raise ValueError(f"vectors' cos_min {cos_min!r} is not the C twin's CQ_COS_MIN 4096")
    cfg = new_config(c, "cq_comp_attitude_config_t", config)
    att = ffi.new("cq_comp_attitude_t *")
    lib.cq_comp_attitude_init(att, cfg)

    def step(row: list) -> list:
        lib.cq_comp_attitude_update(att, *row)
        return [att.roll, att.pitch, att.yaw_rate]

    return step


def _heading(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    cfg = new_config(c, "cq_heading_config_t", config)
    h = ffi.new("cq_heading_t *")
    lib.cq_heading_init(h, cfg)
    null = ffi.NULL

    def step(row: list) -> list:
        rate, roll, pitch, mag = row
        m = null if mag is None else ffi.new("int32_t[3]", mag)
        return [lib.cq_heading_update(h, rate, roll, pitch, m, null)]

    return step


def _altitude(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    cfg = new_config(c, "cq_altitude_filter_config_t", config)
    f = ffi.new("cq_altitude_filter_t *")
    lib.cq_altitude_filter_init(f, cfg)

    def step(row: list) -> list:
        acc, baro = row
        lib.cq_altitude_filter_update(f, acc, baro is not None, baro or 0, False)
        return [f.z, f.vz]

    return step


def _position(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    cfg = new_config(c, "cq_position_axis_config_t", config)
    a = ffi.new("cq_position_axis_t *")
    if lib.cq_position_axis_init(a, cfg) != 0:
        raise ValueError(f"GNSS delay {config.get('delay')!r} updates does not fit the C history")

    def step(row: list) -> list:
        acc, pos, vel = row
        lib.cq_position_axis_update(
            a, acc, pos is not None, pos or 0, vel is not None, vel or 0, False
        )
        return [a.pos, a.vel]

    return step


def _lowpass(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    cfg = new_config(c, "cq_lowpass_config_t", config)
    f = ffi.new("cq_lowpass_t *")
    lib.cq_lowpass_init(f, cfg)
    return lambda row: [lib.cq_lowpass_update(f, row[0])]


def _madgwick(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    m = ffi.new("cq_madgwick_t *")
    lib.cq_madgwick_init(m, _f32(config["beta"]), _f32(config["dt"]))

    def step(row: list) -> list:
        lib.cq_madgwick_update_marg(m, *(_f32(v) for v in row))
        return [_hex32(m.q0), _hex32(m.q1), _hex32(m.q2), _hex32(m.q3)]

    return step


def _mixer(c: ModuleType, config: dict) -> Stepper:
    ffi, lib = c.ffi, c.lib
    out = ffi.new("int32_t[4]")

    def step(row: list) -> list:
        lib.cq_mix(*row, out)
        return list(out)

    return step


def command_q16(twin: ModuleType, commander: Any, text: str) -> int:
    """Call a commander command on the C commander (a ``cq_commander_t *``) the way the
    vectors' ``commands`` write it (``arm()``, ``takeoff(2.0)``, ``goto(5.0, 0.0, -2.0)``):
    its SI arguments become the Q16 values the Python SI method passes on (metres and m/s
    through whole millimetres, radians through whole centidegrees); returns the Result."""
    import ast

    call = ast.parse(text, mode="eval").body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise ValueError(f"not a commander call: {text!r}")
    name = call.func.id
    args = [ast.literal_eval(a) for a in call.args]
    lib, m = twin.lib, cmd.si_length

    def opt(i: int, conv: Callable[[Any], int]) -> tuple[bool, int]:
        return (False, 0) if len(args) <= i or args[i] is None else (True, conv(args[i]))

    if name in ("arm", "disarm", "land", "abort") and not args:
        return int(getattr(lib, f"cq_commander_{name}")(commander))
    if name == "takeoff" and len(args) <= 1:
        return int(lib.cq_commander_takeoff_q16(commander, *opt(0, m)))
    if name == "goto" and 3 <= len(args) <= 5:
        return int(
            lib.cq_commander_goto_q16(
                commander, m(args[0]), m(args[1]), m(args[2]), *opt(3, cmd.si_angle),
                *opt(4, m),
            )
        )  # fmt: skip
    raise ValueError(f"no C replay for the command {text!r}")


def new_firmware(twin: ModuleType, fw: Any) -> Any:
    """A ``cq_firmware_t *`` initialised from a Python Firmware's set-up (:func:`config_of`)."""
    c = twin.ffi.new("cq_firmware_t *")
    if twin.lib.cq_firmware_init(c, config_of(twin, fw)) != 0:
        raise ValueError("the C firmware refuses this configuration")
    return c


def _tick(c: ModuleType, config: dict) -> Stepper:
    from firmware_ref.firmware import Firmware
    from firmware_ref.params import Params

    ffi, lib = c.ffi, c.lib
    fw = new_firmware(c, Firmware(Params(config["params"])))
    commands = {int(k): v for k, v in config.get("commands", {}).items()}
    m = ffi.new("cq_sensors_t *")
    m.az = -fw.gravity
    m.mag = [1 << 16, 0, 0]
    m.link_rx_us = cmd.LINK_NEVER
    out = ffi.new("cq_fc_command_t *")
    k = 0

    def step(row: list) -> list:
        nonlocal k
        if k in commands:
            command_q16(c, ffi.addressof(fw, "commander"), commands[k])
        m.p, m.q, m.r, m.ax, m.ay, m.az, mag, baro, gnss, m.battery_v, m.link_rx_us = row
        if mag is not None:
            m.mag, m.mag_new = mag, True
        if baro is not None:
            m.baro_z, m.baro_new = baro, True
        if gnss is not None:
            m.gnss_n, m.gnss_e, m.gnss_d, m.gnss_vn, m.gnss_ve, m.gnss_vd, m.gnss_ok = gnss
            m.gnss_new = True
        lib.cq_firmware_tick(fw, k * 1000, m, out)
        k += 1
        return [out.armed, out.mode, out.throttle, out.roll, out.pitch, out.yaw]

    return step


#: The vector families the C build replays, by file stem.
FAMILIES: dict[str, Callable[[ModuleType, dict], Stepper]] = {
    "fixed": _fixed,
    "pid": _pid,
    "complementary": _complementary,
    "heading": _heading,
    "altitude": _altitude,
    "position": _position,
    "lowpass": _lowpass,
    "madgwick": _madgwick,
    "mixer": _mixer,
    "tick": _tick,
}


def replay(family: str, data: dict, twin: ModuleType | None = None) -> Mismatch | None:
    """Replay one golden file's rows (``data``, the parsed JSON) through the C build from
    its reset state with the file's ``config``; None when every output of every row is
    bit-exact, else the first :class:`Mismatch` (row index, output name, both values)."""
    if family not in FAMILIES:
        raise ValueError(f"no C replay for vector family {family!r} (have {', '.join(FAMILIES)})")
    step = FAMILIES[family](build() if twin is None else twin, data["config"])
    names = data["outputs"]
    for i, row in enumerate(data["steps"]):
        got = step(row["in"])
        for name, want, have in zip(names, row["out"], got, strict=True):
            if want != have:
                return Mismatch(family, i, name, want, have, row["in"])
    return None


def replay_dir(
    directory: Path, twin: ModuleType | None = None, families: Iterable[str] | None = None
) -> dict[str, tuple[int, Mismatch | None]]:
    """Replay every replayable ``<family>.json`` of a ``corequad-sim vectors`` directory:
    {family: (rows, first mismatch or None)}. A family's missing file raises
    ``FileNotFoundError``."""
    twin = build() if twin is None else twin
    out = {}
    for family in FAMILIES if families is None else families:
        data = json.loads((Path(directory) / f"{family}.json").read_text())
        out[family] = (len(data["steps"]), replay(family, data, twin))
    return out


# -- config structs of the tick's parts (impact, scheduler) ------------------------------------


def _tick_part_fields(obj: Any) -> tuple[str, dict[str, Any]] | None:
    """:func:`config_fields` of an ImpactMonitor or a Scheduler (its five stage groups, in
    ``Firmware``'s order), None for another object."""
    from firmware_ref.firmware import STAGE_GROUPS, Firmware
    from firmware_ref.impact import ImpactMonitor
    from firmware_ref.scheduler import Scheduler

    if isinstance(obj, Firmware):
        return "cq_firmware_config_t", _firmware_fields(obj)
    if isinstance(obj, ImpactMonitor):
        return "cq_impact_config_t", _attrs(obj, ("_limit2", "_hold_us", "_reconverge_us"))
    if isinstance(obj, Scheduler):
        if tuple(obj.groups) != STAGE_GROUPS:
            raise ValueError(
                f"the C scheduler has the groups {STAGE_GROUPS}, not {tuple(obj.groups)}"
            )
        groups = [obj.groups[name] for name in STAGE_GROUPS]
        return "cq_sched_config_t", {
            "period": [g.period for g in groups],
            "phase": [g.phase for g in groups],
            "cycle": obj.cycle,
        }
    return None


def _commander_fields(c: cmd.Commander) -> dict[str, Any]:
    """The commander's set-up integers (Q16, us) and its named missions, in the order of
    ``commander.MISSIONS`` (a name is its index: ``cq_commander_start_mission_named``)."""
    names = (
        "_climb_rate", "_land_rate", "_abort_rate", "_gnss_rate", "_cut_alt", "_landed_speed",
        "_landed_thrust", "_radius", "_mission_speed", "_goto_speed_min", "_goto_speed_max",
        "_min_alt", "_max_alt", "_max_radius", "_takeoff_alt", "_low_v", "_crit_v",
        "_link_timeout_us", "_link_land_us", "_gnss_timeout_us", "_debounce_us",
        "_landed_time_us", "_auto_disarm_us",
    )  # fmt: skip
    missions = list(cmd._MISSIONS_Q16.values())  # at most CQ_CMD_MAX_MISSIONS (4)
    if len(missions) > 4 or not all(1 <= len(wps) <= cmd.MAX_WAYPOINTS for wps in missions):
        raise ValueError("the named missions do not fit cq_commander_config_t")
    return {
        **_attrs(c, names),
        "batt_source": int(c._batt_source),
        "n_missions": len(missions),
        "missions": [{"count": len(wps), "wps": [list(wp) for wp in wps]} for wps in missions],
    }


def _firmware_fields(fw: Any) -> dict[str, Any]:
    """A Firmware's stages' configs (both attitude estimators' from its parameters: the C
    tick runs the one ``est.attitude_filter`` selects)."""
    p, dt = fw.params, fw.scheduler.dt_us("attitude")
    kind = p["est.attitude_filter"]
    if kind not in (0, 1):
        raise ValueError(f"parameter est.attitude_filter: unknown estimator {kind!r}")
    return {
        "sched": config_fields(fw.scheduler)[1],
        "gravity": fw._gravity,
        "attitude_filter": kind,
        "comp": config_fields(est.ComplementaryAHRS(p, dt))[1],
        "madgwick": config_fields(est.MadgwickAHRS(p, dt))[1],
        "impact": config_fields(fw.impact)[1],
        "altitude": config_fields(fw.altitude)[1],
        "horizontal": config_fields(fw.horizontal)[1],
        "commander": config_fields(fw.commander)[1],
        "alt_ctl": config_fields(fw.alt_ctrl)[1],
        "pos_ctl": config_fields(fw.pos_ctrl)[1],
    }
