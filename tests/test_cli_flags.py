"""No command takes an abbreviated flag: a renamed or mistyped flag is refused by name (argparse's allow_abbrev)."""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _tracked_python() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / line for line in out.split()]


def _parser_constructions(tree: ast.AST):
    """Yields (line, call) for every call that makes a parser: ArgumentParser(...), a subclass named *Parser(...),
    and subparsers' add_parser(...)."""
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
        if name == "ArgumentParser" or name == "add_parser" or (name.endswith("Parser") and name.startswith("_")):
            yield node.lineno, node


def test_every_parser_in_the_tree_is_made_without_abbreviations():
    offenders = []
    for path in _tracked_python():
        for line, call in _parser_constructions(ast.parse(path.read_text(), str(path))):
            given = {k.arg: k.value for k in call.keywords}
            if not (isinstance(given.get("allow_abbrev"), ast.Constant) and given["allow_abbrev"].value is False):
                offenders.append(f"{path.relative_to(ROOT)}:{line}")
    assert not offenders, f"parsers that accept abbreviated flags: {offenders}"


def _walk(parser: argparse.ArgumentParser):
    """Yields the parser and every subcommand's parser under it."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _walk(sub)


def _reachable_parsers() -> list[argparse.ArgumentParser]:
    """Returns the parsers of every `dmpc` subcommand, built as the commands build them."""
    from commands import cli, codecs, dashboard, fleet, health, secure, swarm
    from services.agent.config import AgentConfig
    from services.codec_server.config import CodecServerConfig
    from services.codec_trainer.config import CodecTrainerConfig
    from services.common.settings import parser_for
    from services.metrics.config import MetricsConfig
    from services.router import config as router
    from services.simulator.config import SimulatorConfig
    from tools.reproduce import main as reproduce
    from training.main import train_parser

    made = [cli.parser(), dashboard.parser(), fleet.parser(), health.parser(), router.parser(), secure.parser(),
            swarm.parser(), reproduce.parser(), train_parser(), codecs.parser()]
    made += [parser_for(model, model.__name__) for model in (AgentConfig, CodecServerConfig, CodecTrainerConfig,
                                                             MetricsConfig, SimulatorConfig)]
    return [p for top in made for p in _walk(top)]


def test_every_reachable_parser_refuses_abbreviations():
    parsers = _reachable_parsers()
    assert len(parsers) > 20  # every subcommand and sub-subcommand
    assert [p.prog for p in parsers if p.allow_abbrev] == []


@pytest.mark.parametrize("argv, flag", [
    (["swarm", "--mode", "realtime"], "--mode"),  # --timing's old name: once read as --models realtime
    (["simulate", "--agent", "2"], "--agent"),
    (["agent", "--agent", "0"], "--agent"),
    (["reproduce", "table-h20", "--scenario", "1"], "--scenario"),
    (["train", "build", "--quic"], "--quic"),
])
def test_an_abbreviated_flag_is_refused_by_name(argv, flag):
    proc = subprocess.run([sys.executable, "-m", "commands.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert flag in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
