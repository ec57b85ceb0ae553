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
output that differs. Every family but ``tick`` (the whole 1 kHz tick, which needs the
commander, not ported yet) is replayable: :data:`FAMILIES`.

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
    "compiler",
    "config_fields",
    "config_of",
    "default_build_dir",
    "new_config",
    "replay",
    "replay_dir",
]

C_DIR = Path(firmware_ref.__file__).resolve().parent / "c"
SOURCES = ("fixed.c", "control.c", "estimation.c", "mixer.c", "madgwick.c")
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

#: The C API as cffi sees it (the headers of ``firmware_ref/c``, without the macros).
CDEF = """
int32_t fx_sat(int64_t x);
int32_t fx_add(int32_t a, int32_t b);
int32_t fx_sub(int32_t a, int32_t b);
int32_t fx_mul(int32_t a, int32_t b);
int32_t fx_div(int32_t a, int32_t b);
int32_t fx_muldiv(int32_t a, int32_t b, int32_t c);
int32_t fx_shr(int32_t a, int n);
int32_t fx_shl(int32_t a, int n);
int32_t fx_from_int(int32_t n);
int32_t fx_from_float(double x);
double fx_to_float(int32_t a);
int64_t fx_isqrt(int64_t n);
uint64_t fx_isqrt_u64(uint64_t n);
int32_t fx_sqrt(int32_t a);
int32_t fx_sin(int32_t a);
int32_t fx_cos(int32_t a);
void fx_sincos(int32_t a, int32_t *s, int32_t *c);
int32_t fx_atan2(int32_t y, int32_t x);
int32_t fx_atan2_64(int64_t y, int64_t x);
int32_t fx_asin(int32_t a);
int32_t fx_wrap_pi(int32_t a);

typedef struct {
    int32_t kp; int32_t kd; int32_t kd_dt; int64_t ki_dt; int32_t out_limit;
    int64_t integ_limit; int32_t d_alpha;
} cq_pid_config_t;
typedef struct { cq_pid_config_t cfg; int64_t integ; int32_t d; int64_t prev; bool has_prev; }
    cq_pid_t;
void cq_pid_init(cq_pid_t *pid, const cq_pid_config_t *cfg);
void cq_pid_reset(cq_pid_t *pid);
int32_t cq_pid_update(cq_pid_t *pid, int64_t setpoint, int64_t measurement, bool has_rate,
                      int64_t rate, int64_t setpoint_rate);
typedef struct { cq_pid_config_t pid; int32_t hover, throttle_min, throttle_max; }
    cq_altitude_ctl_config_t;
typedef struct { cq_pid_t pid; int32_t hover, throttle_min, throttle_max; } cq_altitude_ctl_t;
void cq_altitude_ctl_init(cq_altitude_ctl_t *c, const cq_altitude_ctl_config_t *cfg);
void cq_altitude_ctl_reset(cq_altitude_ctl_t *c);
int32_t cq_altitude_ctl_update(cq_altitude_ctl_t *c, int32_t z_sp, int32_t z, bool has_vz,
                               int32_t vz, int32_t vz_sp);
typedef struct { cq_pid_config_t x, y; int32_t tilt_max; } cq_position_ctl_config_t;
typedef struct { cq_pid_t x, y; int32_t tilt_max; } cq_position_ctl_t;
void cq_position_ctl_init(cq_position_ctl_t *c, const cq_position_ctl_config_t *cfg);
void cq_position_ctl_reset(cq_position_ctl_t *c);
void cq_position_ctl_update(cq_position_ctl_t *c, int32_t n_sp, int32_t e_sp, int32_t n,
                            int32_t e, int32_t yaw, bool has_vel, int32_t vn, int32_t ve,
                            int32_t vn_sp, int32_t ve_sp, int32_t out[2]);
typedef struct { cq_pid_config_t roll, pitch, yaw; } cq_axes_ctl_config_t;
typedef struct { cq_pid_t roll, pitch, yaw; } cq_axes_ctl_t;
void cq_axes_ctl_init(cq_axes_ctl_t *c, const cq_axes_ctl_config_t *cfg);
void cq_axes_ctl_reset(cq_axes_ctl_t *c);
void cq_attitude_ctl_update(cq_axes_ctl_t *c, int32_t roll_sp, int32_t pitch_sp, int32_t yaw_sp,
                            int32_t roll, int32_t pitch, int32_t yaw, int32_t out[3]);
void cq_rate_ctl_update(cq_axes_ctl_t *c, int32_t p_sp, int32_t q_sp, int32_t r_sp, int32_t p,
                        int32_t q, int32_t r, int32_t out[3]);

void cq_tilt(int32_t roll, int32_t pitch, int32_t tilt[4]);
void cq_accel_ned_tilt(const int32_t tilt[4], int32_t yaw, int32_t fx_, int32_t fy, int32_t fz,
                       int32_t gravity, int32_t out[3]);
void cq_accel_ned(int32_t roll, int32_t pitch, int32_t yaw, int32_t fx_, int32_t fy, int32_t fz,
                  int32_t gravity, int32_t out[3]);
int32_t cq_mag_heading_tilt(int32_t mx, int32_t my, int32_t mz, const int32_t tilt[4],
                            int32_t declination);
int32_t cq_mag_heading(int32_t mx, int32_t my, int32_t mz, int32_t roll, int32_t pitch,
                       int32_t declination);
typedef struct { int64_t dt32; int64_t k32; bool small; } cq_comp_attitude_config_t;
typedef struct {
    cq_comp_attitude_config_t cfg; int64_t roll32, pitch32; int32_t roll, pitch;
    int32_t tilt[4]; int32_t yaw_rate;
} cq_comp_attitude_t;
void cq_comp_attitude_init(cq_comp_attitude_t *a, const cq_comp_attitude_config_t *cfg);
void cq_comp_attitude_reset(cq_comp_attitude_t *a, int32_t roll, int32_t pitch);
void cq_comp_attitude_update(cq_comp_attitude_t *a, int32_t p, int32_t q, int32_t r, int32_t ax,
                             int32_t ay, int32_t az);
typedef struct { int64_t dt32; int64_t k32; int32_t decl; } cq_heading_config_t;
typedef struct { cq_heading_config_t cfg; int64_t yaw32; int32_t yaw; bool initialised; }
    cq_heading_t;
void cq_heading_init(cq_heading_t *h, const cq_heading_config_t *cfg);
void cq_heading_reset(cq_heading_t *h, bool has_yaw, int32_t yaw);
int32_t cq_heading_update(cq_heading_t *h, int32_t yaw_rate, int32_t roll, int32_t pitch,
                          const int32_t *mag, const int32_t *tilt);
typedef struct { cq_comp_attitude_config_t attitude; cq_heading_config_t heading; }
    cq_comp_ahrs_config_t;
typedef struct {
    cq_comp_attitude_t attitude; cq_heading_t heading; int32_t roll, pitch, yaw;
} cq_comp_ahrs_t;
void cq_comp_ahrs_init(cq_comp_ahrs_t *s, const cq_comp_ahrs_config_t *cfg);
void cq_comp_ahrs_update(cq_comp_ahrs_t *s, int32_t p, int32_t q, int32_t r, int32_t ax,
                         int32_t ay, int32_t az, const int32_t *mag, int32_t out[3]);
typedef struct { int64_t dt32, kp32, kv32; int32_t max_steps; } cq_altitude_filter_config_t;
typedef struct {
    cq_altitude_filter_config_t cfg; int64_t z32, v32; int32_t steps; int32_t z, vz;
    bool initialised;
} cq_altitude_filter_t;
void cq_altitude_filter_init(cq_altitude_filter_t *f, const cq_altitude_filter_config_t *cfg);
void cq_altitude_filter_reset(cq_altitude_filter_t *f);
void cq_altitude_filter_update(cq_altitude_filter_t *f, int32_t acc_down, bool has_baro,
                               int32_t z_baro);
typedef struct {
    int64_t dt32, kp32, kv32, kvv32; int32_t delay; int32_t max_steps;
} cq_position_axis_config_t;
typedef struct {
    cq_position_axis_config_t cfg; int64_t p32, v32; int64_t off_p, off_v;
    int64_t hist_p[...]; int64_t hist_v[...]; int32_t idx, steps; int32_t pos, vel;
    bool initialised;
} cq_position_axis_t;
int cq_position_axis_init(cq_position_axis_t *a, const cq_position_axis_config_t *cfg);
void cq_position_axis_reset(cq_position_axis_t *a);
void cq_position_axis_update(cq_position_axis_t *a, int32_t acc, bool has_pos, int32_t pos,
                             bool has_vel, int32_t vel, bool reset_vel);
typedef struct { cq_position_axis_t north, east; } cq_horizontal_filter_t;
int cq_horizontal_filter_init(cq_horizontal_filter_t *f, const cq_position_axis_config_t *cfg);
void cq_horizontal_filter_update(cq_horizontal_filter_t *f, int32_t acc_n, int32_t acc_e,
                                 const int32_t *fix, const int32_t *vel, bool reset_vel,
                                 int32_t out[4]);
typedef struct { int64_t k32; } cq_lowpass_config_t;
typedef struct { cq_lowpass_config_t cfg; int64_t y32; int32_t y; bool initialised; }
    cq_lowpass_t;
void cq_lowpass_init(cq_lowpass_t *f, const cq_lowpass_config_t *cfg);
void cq_lowpass_reset(cq_lowpass_t *f);
int32_t cq_lowpass_update(cq_lowpass_t *f, int32_t x);

void cq_mix(int32_t throttle, int32_t d_roll, int32_t d_pitch, int32_t d_yaw, int32_t out[4]);

typedef struct { float beta; float dt; float q0, q1, q2, q3; } cq_madgwick_t;
void cq_madgwick_init(cq_madgwick_t *m, float beta, float dt);
void cq_madgwick_reset(cq_madgwick_t *m);
void cq_madgwick_update_imu(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay,
                            float az);
void cq_madgwick_update_marg(cq_madgwick_t *m, float gx, float gy, float gz, float ax, float ay,
                             float az, float mx, float my, float mz);
void cq_madgwick_euler(const cq_madgwick_t *m, float out[3]);
float cq_atan2f(float y, float x);
float cq_asinf(float s);
typedef struct { float beta, dt, decl; } cq_madgwick_ahrs_config_t;
typedef struct {
    cq_madgwick_t filter; float decl; bool has_mag; float mag[3]; int32_t roll, pitch, yaw;
} cq_madgwick_ahrs_t;
void cq_madgwick_ahrs_init(cq_madgwick_ahrs_t *s, const cq_madgwick_ahrs_config_t *cfg);
void cq_madgwick_ahrs_update(cq_madgwick_ahrs_t *s, int32_t p, int32_t q, int32_t r, int32_t ax,
                             int32_t ay, int32_t az, const int32_t *mag, int32_t out[3]);
"""

_HEADERS = ("fixed.h", "control.h", "estimation.h", "mixer.h", "madgwick.h")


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
    for path in sorted([*C_DIR.glob("*.c"), *C_DIR.glob("*.h")]):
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
        return "cq_altitude_filter_config_t", _attrs(obj, ("_dt32", "_kp32", "_kv32", "_max_steps"))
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
        lib.cq_altitude_filter_update(f, acc, baro is not None, baro or 0)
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


#: The vector families the C build replays, by file stem (``tick`` needs the commander).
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
