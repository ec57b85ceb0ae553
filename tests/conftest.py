"""Fixtures shared by the whole suite."""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXED_C = ROOT / "firmware_ref" / "c" / "fixed.c"


def need_compiler(compiler: str | None) -> str:
    """The compiler found, else a skip (a failure on CI, where the C twin must be checked)."""
    if compiler is None:
        if os.environ.get("CI"):
            pytest.fail("no C compiler on CI: the C twin must be checked there")
        pytest.skip("no C compiler (cc) on this machine: the C twin is not checked")
    return compiler


@pytest.fixture(scope="session")
def libfixed_path(tmp_path_factory) -> Path:
    """The C twin of the fixed-point core, ``fixed.c``, built once as
    ``cc -std=c99 -O2 -Wall -Werror`` into a shared library (skipped without a compiler,
    except on CI, where it must run)."""
    compiler = need_compiler(shutil.which(os.environ.get("CC", "cc")))
    lib = tmp_path_factory.mktemp("libfixed") / "libfixed.so"
    flags = ["-std=c99", "-O2", "-Wall", "-Werror", "-shared", "-fPIC"]
    subprocess.run(
        [compiler, *flags, "-o", str(lib), str(FIXED_C), "-lm"], check=True, capture_output=True
    )
    return lib


@pytest.fixture
def libfixed_c(libfixed_path) -> ctypes.CDLL:
    """The C twin loaded for one test: its functions' ``argtypes`` are the test's own."""
    return ctypes.CDLL(str(libfixed_path))


@pytest.fixture(scope="session")
def c_twin():
    """The C twin of the flight logic (``firmware_ref/c``) built by cffi, as
    ``corequad-sim build-c`` builds it (cached under ``build/ctwin`` by a hash of the
    sources: a rebuild only when they change); skipped without a compiler, except on CI."""
    from sim_bridge.studies import ctwin

    need_compiler(ctwin.compiler())
    return ctwin.build()
