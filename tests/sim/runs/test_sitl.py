"""The SITL runner's parts that need no Betaflight: building in a source tree (a fake tree
whose Makefile records how it was called) and the command-line rewrite that hands the built
binary to the re-executed run."""

from __future__ import annotations

import shutil

import pytest

from sim_bridge.cli import _with_option
from sim_bridge.runs import sitl

MAKEFILE = """\
all:
\tmkdir -p obj/main
\tprintf '#!/bin/sh\\n' > obj/main/betaflight_SITL.elf
\tchmod +x obj/main/betaflight_SITL.elf
\techo "TARGET=$(TARGET) ARM_SDK_DIR=$(ARM_SDK_DIR)" > made.txt
"""

needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def fake_tree(root, makefile=MAKEFILE, tools="ARM_SDK_DIR ?= $(TOOLS_DIR)/gcc-arm\n"):
    (root / "src" / "main").mkdir(parents=True)
    (root / "mk").mkdir()
    (root / "mk" / "tools.mk").write_text(tools)
    (root / "Makefile").write_text(makefile)
    return root


@needs_make
def test_build_runs_stock_make_target_sitl_and_returns_the_binary(tmp_path):
    tree = fake_tree(tmp_path / "betaflight")
    (tree / "lib" / "modules" / "dronecan" / "libcanard").mkdir(parents=True)
    (tree / "lib" / "modules" / "dronecan" / "libcanard" / "canard.c").write_text("")
    assert sitl.is_source_tree(tree) and not sitl.is_source_tree(tmp_path)
    binary = sitl.build(tree)
    assert binary == (tree / "obj" / "main" / "betaflight_SITL.elf").resolve()
    made = (tree / "made.txt").read_text().split()
    assert made[0] == "TARGET=SITL"
    assert made[1].startswith("ARM_SDK_DIR=") and "no-arm-sdk" in made[1]  # 4.5's Makefile
    # a missing submodule gets its marker; a present one (with files) is left as it is
    assert (tree / "src" / "config" / ".git").is_file()
    assert not (tree / "lib" / "modules" / "dronecan" / "libcanard" / ".git").exists()
    assert (tree / sitl.BUILD_LOG).read_text().startswith(shutil.which("make"))


@needs_make
def test_a_tree_without_arm_sdk_dir_gets_none_and_a_failed_make_is_one_line(tmp_path):
    tree = fake_tree(tmp_path / "a", tools="# no ARM SDK here\n")
    sitl.build(tree)
    assert (tree / "made.txt").read_text().split()[1] == "ARM_SDK_DIR="
    broken = fake_tree(
        tmp_path / "b", makefile="all:\n\t@echo 'src/main/x.c: error: boom'\n\tfalse\n"
    )
    with pytest.raises(sitl.SitlError, match=r"make TARGET=SITL failed .*exit 2.*boom"):
        sitl.build(broken)
    with pytest.raises(sitl.SitlError, match="not a Betaflight source tree"):
        sitl.build(tmp_path)


def test_the_rerun_gets_the_built_binary_in_place_of_the_tree():
    argv = ["sil", "hover", "--fc", "betaflight-sitl", "--sitl", "/src/bf", "--no-plot"]
    assert _with_option(argv, "--sitl", "/src/bf/obj/main/betaflight_SITL.elf") == [
        "sil", "hover", "--fc", "betaflight-sitl", "--sitl",
        "/src/bf/obj/main/betaflight_SITL.elf", "--no-plot",
    ]  # fmt: skip
    assert _with_option(["--sitl=/t"], "--sitl", "/b") == ["--sitl=/b"]
