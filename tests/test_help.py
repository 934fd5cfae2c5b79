"""Every command's --help: each option listed once, no template text, no issue references."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
NODE_COMMANDS = ["packcool-sim", "packcool-controller", "packcool-trainer", "packcool-recorder", "packcool-live"]
CLIS = [[sys.executable, "-m", "packcool_trainer.train"], [sys.executable, "-m", "packcool_controller.evaluate"],
        [sys.executable, "-m", "packcool_trainer.greedy_dagger"], [sys.executable, "-m", "packcool_trainer.distill"],
        [sys.executable, str(REPO / "run_system.py")], [str(BIN / "packcool-identify")],
        [str(BIN / "packcool-design")],
        [sys.executable, str(REPO / "scripts" / "robustness.py")], [sys.executable, str(REPO / "scripts" / "reproduce.py")],
        *([str(BIN / "packcool-bag"), command] for command in ("info", "summary", "plot", "export", "compare", "play",
                                                                 "recover"))]
FORBIDDEN = re.compile(r"issue|item\.|metadata\[|\{[a-z_]+\}")


@pytest.fixture(scope="module", autouse=True)
def _launch_all(help_output):
    """Start every --help of this module, two at a time, before the first test reads its own."""
    help_output.prefetch([[str(BIN / command), "--help"] for command in NODE_COMMANDS] + [[*command, "--help"]
                                                                                        for command in CLIS])
    yield
    help_output.drain()


def help_text(help_output, command: list[str]) -> str:
    """``command --help``'s stdout (one launch per session, shared with the other tests that read it)."""
    result, _ = help_output(*command, "--help")
    assert result.returncode == 0 and result.stderr == "", result.stderr
    return result.stdout


@pytest.mark.parametrize("command", NODE_COMMANDS)
def test_node_help_lists_each_parameter_once(help_output, command):
    text = help_text(help_output, [str(BIN / command)])
    names = re.findall(r"^  ([\w.]+) = ", text, flags=re.MULTILINE)
    assert names and len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
    assert not FORBIDDEN.search(text), FORBIDDEN.search(text)
    if command == "packcool-trainer":
        assert {"algorithm", "gae_lambda", "critic_process", "sims", "plant.nx"} <= set(names)
    assert ("scheduler_slice" in names) == (command in ("packcool-sim", "packcool-controller", "packcool-trainer"))


@pytest.mark.parametrize("command", CLIS, ids=lambda command: " ".join(Path(part).name for part in command[1:]))
def test_cli_help_lists_each_option_once(help_output, command):
    text = help_text(help_output, command)
    options = re.findall(r"^  (--[\w-]+)", text, flags=re.MULTILINE)
    assert len(options) == len(set(options)), options
    assert not FORBIDDEN.search(text), FORBIDDEN.search(text)



@pytest.mark.parametrize("unbuffered", ["1", ""], ids=["unbuffered", "buffered"])
def test_a_command_ends_quietly_when_its_reader_has_gone(tmp_path, unbuffered):
    """`cmd | head` closes the pipe early: the command ends with status 128 + SIGPIPE, no traceback and no error
    line (it was a BrokenPipeError traceback, or "error: [Errno 32] Broken pipe" where a command caught OSError),
    whether stdout is buffered (the write fails at the last flush) or not (at the print). Real output: argparse's
    --help swallows the error itself, so it is a node's --help here."""
    commands = [[sys.executable, "-m", "packcool_controller.evaluate", "--policy", "pi", "--ics",
                 str(REPO / "tests" / "data" / "ics_public.npz")],
                [sys.executable, str(REPO / "scripts" / "robustness.py"), "--figure-only", "--json",
                 str(REPO / "docs" / "robustness.json"), "--figure", str(tmp_path / "robustness.png")],
                [str(BIN / "packcool-design"), "--plant", str(REPO / "config" / "plant.yaml"), "--out",
                 str(tmp_path / "design"), "--minutes", "0", "--ics", "1", "--optimum-ics", "0", "--controllers", "pi"],
                [str(BIN / "packcool-controller"), "--help"]]
    environment = {name: value for name, value in os.environ.items() if name != "PYTHONUNBUFFERED"}
    if unbuffered:
        environment["PYTHONUNBUFFERED"] = unbuffered
    read_end, write_end = os.pipe()
    os.close(read_end)                       # no reader from the start: the first write fails, deterministically
    try:
        launched = [(command, subprocess.Popen(command, stdout=write_end, stderr=subprocess.PIPE, text=True,
                                               env=environment)) for command in commands]
    finally:
        os.close(write_end)
    for command, process in launched:
        _, stderr = process.communicate(timeout=300)
        assert process.returncode == 128 + signal.SIGPIPE, (command, process.returncode, stderr)
        assert "Traceback" not in stderr and "error" not in stderr.lower(), (command, stderr)
