"""The ``lyap`` command's help, version and progress output (no numerics: these tests compile nothing)."""
import argparse
import importlib.metadata
import io
import pathlib
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from lyap_monitor import cli, systems
from lyap_monitor.cli import common

REPO = pathlib.Path(__file__).resolve().parents[1]
LYAP = pathlib.Path(sys.executable).parent / "lyap"


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def test_spectrum_help_lists_the_registered_systems():
    proc = subprocess.run([str(LYAP), "spectrum", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    text = " ".join(proc.stdout.split())  # argparse wraps lines
    assert "see 'lyap spectrum --help'" not in text
    assert "one of " + ", ".join(systems.names()) in text, text


@pytest.mark.parametrize("name", cli.SUBCOMMANDS)
def test_every_option_and_positional_is_described_with_one_default(name):
    parser = subparsers()[name]
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"lyap {name}: {action.option_strings or action.dest} has no help"
        shown = formatter._expand_help(action)
        assert "(default: None)" not in shown and len(re.findall(r"\bdefault\b", shown)) <= 1, (name, shown)


def test_help_states_a_value_default_once():
    shown = subparsers()["spectrum"].format_help()
    assert "(default: qr)" in shown  # a value default is still shown
    assert "(default: the system's) (default" not in " ".join(shown.split())


def test_version_is_the_package_version():
    proc = subprocess.run([str(LYAP), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    xml_version = ET.parse(REPO / "package.xml").getroot().findtext("version")
    assert proc.stdout.split()[-1] == importlib.metadata.version("lyap_monitor") == xml_version


@pytest.mark.parametrize("argv", [["--help"], ["--version"]] + [[name, "--help"] for name in cli.SUBCOMMANDS])
def test_help_imports_neither_jax_nor_mujoco(argv):
    """`-X importtime` lists every module the process imported: none of JAX, MuJoCo, rosbags or matplotlib."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "lyap_monitor.cli", *argv],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    imported = {line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert "lyap_monitor.cli" in imported  # the listing works
    heavy = sorted(m for m in imported if m.split(".")[0] in ("jax", "jaxlib", "mujoco", "rosbags", "matplotlib"))
    assert not heavy, heavy


def test_progress_off_a_terminal_is_one_final_line(monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with common.progress("analyze", 3, "states", "fd Jacobians") as bar:
        for _ in range(3):
            bar.update(1)
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and re.fullmatch(r"lyap analyze: fd Jacobians 3/3 states in \d+\.\d s", lines[0]), lines


def test_progress_on_a_terminal_draws_a_tqdm_bar(monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self):
            return True
    err = Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    with common.progress("bag", 4, "messages", "reading") as bar:
        bar.update(4)
    assert "\r" in err.getvalue() and "4/4" in err.getvalue() and "100%" in err.getvalue()


def test_progress_prints_nothing_when_the_command_fails(monkeypatch):
    """An error stays the one line the entry point prints."""
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with pytest.raises(RuntimeError):
        with common.progress("bag", 10, "messages") as bar:
            bar.update(2)
            raise RuntimeError("damaged")
    assert err.getvalue() == ""


def test_optimize_progress_follows_the_iterations(monkeypatch):
    from lyap_monitor.cli import optimize
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with common.progress("optimize", 3, "iterations", "Adam") as bar:
        update = optimize.progress_callback(bar)
        for i in range(1, 4):
            update(dict(iteration=i, loss=1.0 / i, cost=0.5, robustness=-20.0 - i, accepted=i != 2,
                        reason="rejected: less robust"))
        assert bar.n == 3 and "L=-23 1/s" in bar.postfix
    assert err.getvalue().startswith("lyap optimize: Adam 3/3 iterations in ")
