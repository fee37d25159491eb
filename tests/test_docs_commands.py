"""The commands the docs show work as shown, checked the way doctests check examples.

The rule (docs/testing.md, "Commands in the docs"): in README.md and docs/*.md a fenced block
whose info string starts with ``sh`` holds commands to type as they stand.

- ``sh``: every line that starts with ``hil`` or ``python3 -m hil`` must parse with the ``hil``
  command's own argument parser (no command runs: some need a rig, root or minutes);
- ``sh cheap``: every line is run, from a fresh temporary folder (``hil`` as ``python -m hil``
  with this interpreter), and must exit 0 within :data:`TIMEOUT_S`; a command still running
  then is killed by its pid and fails the test.

Other blocks (no info string, ``text``, ``toml``, ``python``) are output, synopses or files
and are not run. A trailing ``&`` and ``# comments`` are dropped; ``$VAR`` words stand for
a number (the recipes' shared epoch ``$T``).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from hil.tools.cli import COMMANDS, parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))
TIMEOUT_S = 60.0
_FENCE = re.compile(r"^```(.*)$")
_HIL = re.compile(r"^(?:hil|python3? -m hil)(?:\s|$)")


def fenced_commands(path: Path) -> list[tuple[str, int, str]]:
    """(kind, line number, command) for every command line of the ``sh`` blocks of ``path``:
    kind ``cheap`` (run it) or ``parse`` (parse it)."""
    out: list[tuple[str, int, str]] = []
    info: str | None = None
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        m = _FENCE.match(raw.strip())
        if m:
            info = m.group(1).strip() if info is None else None
            continue
        if info is None or info.split()[:1] != ["sh"]:
            continue
        line = raw.split(" #", 1)[0].strip()
        if raw.strip().startswith("#"):
            continue
        line = line.removesuffix("&").strip()
        if not line:
            continue
        if "cheap" in info.split()[1:]:
            out.append(("cheap", n, line))
        elif _HIL.match(line):
            out.append(("parse", n, line))
    return out


def _argv(line: str) -> list[str]:
    words = ["1" if w.startswith("$") else w for w in shlex.split(line)]
    return words[1:] if words[0] == "hil" else words[3:]


ALL = [(p, kind, n, line) for p in DOCS for kind, n, line in fenced_commands(p)]


def _id(item) -> str:
    p, kind, n, line = item
    return f"{p.relative_to(ROOT)}:{n}: {line}"


def test_the_rule_reads_the_blocks_it_should(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("```sh cheap\nhil --help   # a comment\n```\n\n```sh\n# a comment line\nhil rig --rig r.toml &\n"
                   "ip link set can0 up\n```\n\n```text\nhil sim [--duration S]\n```\n\n```\nhil nonsense\n```\n",
                   encoding="utf-8")
    assert fenced_commands(doc) == [("cheap", 2, "hil --help"), ("parse", 7, "hil rig --rig r.toml")]
    assert _argv("python3 -m hil rig --epoch $T") == ["rig", "--epoch", "1"]


def test_the_docs_show_commands_of_both_kinds():
    kinds = {kind for _, kind, _, _ in ALL}
    assert kinds == {"cheap", "parse"}, f"no fenced sh blocks found to check: {kinds}"


@pytest.mark.parametrize("item", [i for i in ALL if i[1] == "parse"], ids=_id)
def test_a_shown_command_parses(item):
    path, _, n, line = item
    argv = _argv(line)
    name = next((a for a in argv if not a.startswith("-")), None)
    assert name in {c.name for c in COMMANDS}, f"{path.name}:{n}: {line}: no such hil command"
    try:
        parser([name]).parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"{path.name}:{n}: {line}: hil refuses it (exit {exc.code})")


@pytest.mark.parametrize("item", [i for i in ALL if i[1] == "cheap"], ids=_id)
def test_a_cheap_command_runs(item, tmp_path):
    path, _, n, line = item
    words = shlex.split(line)
    if words[0] == "hil":
        words = [sys.executable, "-m", "hil", *words[1:]]
    elif words[0] in ("python3", "python"):
        words[0] = sys.executable
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(words, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        out, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()                       # by its pid
        out, _ = proc.communicate()
        pytest.fail(f"{path.name}:{n}: {line}: still running after {TIMEOUT_S:g} s, killed\n{out[-2000:]}")
    assert proc.returncode == 0, f"{path.name}:{n}: {line}: exit {proc.returncode}\n{out[-2000:]}"


_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_every_relative_link_of_the_docs_leads_somewhere():
    """Each section moved out of the README is one click away: every relative link of README.md
    and docs/*.md names a file or folder that exists."""
    bad = []
    for path in DOCS:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for target in _LINK.findall(line):
                if "://" in target or target.startswith("mailto:"):
                    continue
                if not (path.parent / target).exists():
                    bad.append(f"{path.relative_to(ROOT)}:{n}: {target}")
    assert not bad, "links to nothing:\n" + "\n".join(bad)
