"""Find every float operation the firmware performs inside a call (``Firmware.tick``).

The ESP32's tick is integer arithmetic; the Python reference holds to it, and this tracer is
how that is checked. While the traced call runs, every frame of code under the watched
packages (``firmware_ref`` and ``protocol``: the firmware and the codecs it parses with) is
followed, and a finding is recorded for

- a line about to run that holds a float or complex constant, or a true division ``/``
  (which makes a float of two ints): found in the code object's bytecode, before it runs;
- a call into a C function that computes in floats (``math``'s float functions, ``float``,
  ``numpy``) from a watched frame (the profile hook);
- a float (Python ``float``, ``complex`` or a ``numpy`` floating scalar) among a watched
  frame's locals, its return value, or the attributes of its ``self`` when it returns
  (shallowly: a tuple or list of them is looked into one level).

That catches a float whether it is written in the code, computed by a C call, read from a
parameter or carried in an object's state; it does not see a float that lives only on the
interpreter's value stack between two C calls of a single line (say ``int(a.b * 2)`` with a
float attribute ``b`` of an object that is not a watched frame's ``self``). ``allow`` names
functions (``module:qualname``) whose floats are by design (the float32 Madgwick filter).

Each finding is ``(where, what)``: ``firmware_ref/drivers/ms5611.py:260 in AltitudeTable.__init__``
and, for example, ``float constant 1.0`` or ``call math.pow``. Findings are deduplicated.
"""

from __future__ import annotations

import dis
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from types import CodeType, FrameType
from typing import Any

import numpy as np

__all__ = ["FloatTrace", "trace_floats"]

_ROOT = Path(__file__).resolve().parents[2]
WATCHED = ("firmware_ref", "protocol")

# BINARY_OP's argument for / and /= (Include/opcode.h: NB_TRUE_DIVIDE, NB_INPLACE_TRUE_DIVIDE)
_TRUE_DIVIDE_ARGS = frozenset({11, 24})
_INT_MATH = frozenset({"isqrt", "gcd", "lcm", "comb", "perm", "factorial", "prod"})
_FLOAT_TYPES = (float, complex, np.floating, np.complexfloating)


def _is_float(value: Any) -> bool:
    if isinstance(value, _FLOAT_TYPES):
        return True
    if type(value) in (tuple, list):
        return any(isinstance(v, _FLOAT_TYPES) for v in value)
    return False


def _float_c_call(fn: Any) -> str | None:
    """What a C function computes in floats, or None."""
    if fn is float:
        return "call float"
    module = getattr(fn, "__module__", None) or ""
    name = getattr(fn, "__name__", "?")
    if module == "math" and name not in _INT_MATH:
        return f"call math.{name}"
    if module.startswith("numpy"):
        return f"call numpy {name}"
    self = getattr(fn, "__self__", None)
    if isinstance(self, _FLOAT_TYPES):
        return f"call {type(self).__name__}.{name}"
    return None


class FloatTrace:
    """A tracer over calls to ``run``; ``findings`` holds ``(where, what)`` pairs."""

    def __init__(self, watched: Iterable[str] = WATCHED, allow: Iterable[str] = ()) -> None:
        # the packages' files, and the code they compile at import (protocol.nmea's
        # decoders are named "<protocol.nmea decoder GGA 14>")
        self._dirs = tuple(str(_ROOT / w) + "/" for w in watched) + tuple(f"<{w}." for w in watched)
        self._allow = frozenset(allow)
        self._watch: dict[CodeType, dict[int, str] | None] = {}
        self._entry: FrameType | None = None
        self._hook = self._local  # one bound method, so that frames' f_trace compare by identity
        #: (where, kind of finding) -> [count, the first value seen]
        self.findings: dict[tuple[str, str], list] = {}

    # -- which code is watched, and what its bytecode holds ---------------------------------

    def _static(self, code: CodeType) -> dict[int, str] | None:
        """None for code that is not watched; else the lines holding float operations."""
        try:
            return self._watch[code]
        except KeyError:
            pass
        watched = code.co_filename.startswith(self._dirs) and (
            f"{self._module(code)}:{code.co_qualname}" not in self._allow
        )
        lines: dict[int, str] | None = None
        if watched:
            lines = {}
            line = code.co_firstlineno
            for ins in dis.get_instructions(code):
                if ins.starts_line is not None:
                    line = ins.starts_line
                what = None
                if ins.opname == "LOAD_CONST" and isinstance(ins.argval, (float, complex)):
                    what = f"float constant {ins.argval!r}"
                elif ins.opname == "BINARY_OP" and ins.arg in _TRUE_DIVIDE_ARGS:
                    what = "true division"
                if what is not None:
                    lines.setdefault(line, what)
        self._watch[code] = lines
        return lines

    @staticmethod
    def _module(code: CodeType) -> str:
        if code.co_filename.startswith("<"):
            return code.co_filename
        rel = Path(code.co_filename).resolve().relative_to(_ROOT).with_suffix("")
        return ".".join(rel.parts)

    def _where(self, frame: FrameType) -> str:
        code = frame.f_code
        name = code.co_filename
        if not name.startswith("<"):
            name = str(Path(name).resolve().relative_to(_ROOT))
        return f"{name}:{frame.f_lineno} in {code.co_qualname}"

    def _found(self, frame: FrameType, what: str, value: Any = None) -> None:
        key = (self._where(frame), what)
        entry = self.findings.get(key)
        if entry is None:
            self.findings[key] = [1, value]
        else:
            entry[0] += 1

    # -- the hooks ---------------------------------------------------------------------------

    def _trace(self, frame: FrameType, event: str, arg: Any) -> Callable | None:
        if event != "call":
            return None
        caller = frame.f_back
        if caller is not self._entry and (caller is None or caller.f_trace is not self._hook):
            return None  # code the watched code did not call (the simulated world)
        lines = self._static(frame.f_code)
        if lines is None:
            return None
        if not lines:
            frame.f_trace_lines = False  # nothing to see line by line: returns only
        return self._hook

    def _local(self, frame: FrameType, event: str, arg: Any) -> Callable:
        if event == "line":
            what = self._watch[frame.f_code].get(frame.f_lineno)  # type: ignore[union-attr]
            if what is not None:
                self._found(frame, what)
        elif event == "return":
            self._check_frame(frame, arg)
        return self._hook

    def _check_frame(self, frame: FrameType, value: Any) -> None:
        if _is_float(value):
            self._found(frame, "returns a float", value)
        for name, v in frame.f_locals.items():
            if _is_float(v):
                self._found(frame, f"local {name}", v)
        obj = frame.f_locals.get("self")
        if obj is None:
            return
        for name in _attributes(obj):
            try:
                v = getattr(obj, name)
            except AttributeError:
                continue
            if _is_float(v):
                self._found(frame, f"attribute {type(obj).__name__}.{name}", v)

    def _profile(self, frame: FrameType, event: str, arg: Any) -> None:
        if event != "c_call" or frame.f_trace is not self._hook:
            return
        what = _float_c_call(arg)
        if what is not None:
            self._found(frame, what)

    # -- running -----------------------------------------------------------------------------

    def run(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)`` with the hooks set; returns its result."""
        old_trace, old_profile = sys.gettrace(), sys.getprofile()
        self._entry = sys._getframe()
        sys.settrace(self._trace)
        sys.setprofile(self._profile)
        try:
            return fn(*args, **kwargs)
        finally:
            sys.settrace(old_trace)
            sys.setprofile(old_profile)

    def report(self) -> list[str]:
        """One line per finding, ``where: what (e.g. value, ×count)``, sorted."""
        out = []
        for (where, what), (n, value) in sorted(self.findings.items()):
            example = "" if value is None else f"e.g. {value!r}, "
            out.append(f"{where}: {what} ({example}×{n})")
        return out


def _attributes(obj: Any) -> list[str]:
    names: list[str] = []
    d = getattr(obj, "__dict__", None)
    if isinstance(d, dict):
        names.extend(d)
    for cls in type(obj).__mro__:
        slots = cls.__dict__.get("__slots__", ())
        names.extend((slots,) if isinstance(slots, str) else slots)
    return names


def trace_floats(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> FloatTrace:
    """Run ``fn`` once under a :class:`FloatTrace`; return the tracer (its ``findings``)."""
    t = FloatTrace()
    t.run(fn, *args, **kwargs)
    return t
