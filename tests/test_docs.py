"""The documents' examples run as printed: every ```python block of README.md and docs/*.md;
and every `python scripts/...` command they show parses."""

import argparse
import dataclasses
import functools
import pathlib
import re
import shlex
from unittest import mock

import pytest

from helpers import script_module

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def python_blocks():
    for doc in DOCUMENTS:
        text = doc.read_text()
        for match in re.finditer(r"```python\n(.*?)```", text, re.S):
            line = text[:match.start()].count("\n") + 1
            yield pytest.param(match.group(1), id=f"{doc.relative_to(ROOT)}:{line}")


@pytest.mark.slow
@pytest.mark.parametrize("code", list(python_blocks()))
def test_python_block_runs(code, monkeypatch):
    monkeypatch.chdir(ROOT)           # the examples name files from the project root
    exec(compile(code, "<document>", "exec"), {"__name__": "__doc_example__"})


def test_the_documents_have_examples():
    assert len(list(python_blocks())) >= 3


# The shell commands the documents show: every `python scripts/<name>.py ...` in a shell block
# (```bash, ```sh, ```console or unlabelled), in an indented code line, or in an inline `span`,
# must name a script that exists and whose arguments its argparse accepts. Only parsing is
# checked: paths like runs/x are placeholders. The documents: README.md, RESULTS.md,
# BENCHMARKS.md and every .md under docs/.
SHELL_DOCUMENTS = [*sorted(ROOT.glob("*.md")), *sorted((ROOT / "docs").rglob("*.md"))]
SHELL_FENCES = {"", "bash", "sh", "shell", "console", "zsh"}
SCRIPT_TOKEN = re.compile(r"(?:\./)?scripts/([\w-]+)\.py")
WHOLE_VARIABLE = re.compile(r"\$\w+|\$\{\w+\}")       # a word the shell may split into flags
OPTIONAL = re.compile(r"(?<!\S)\[(?=-)")              # `[--substeps 12]`: a flag one may add


@dataclasses.dataclass(frozen=True)
class Command:
    script: str            # scripts/<script>.py
    argv: tuple
    where: str             # document:line


def code_lines(text):
    """[(line number, text)] of the document's shell code: fenced blocks in SHELL_FENCES and
    indented code lines, with `\\` continuations joined; and its inline `spans` (line breaks
    in a span become spaces)."""
    found, prose = [], []
    fence, joined, start = None, "", 0
    for number, line in enumerate(text.splitlines(), 1):
        opening = re.match(r"\s*(```|~~~)\s*([\w+-]*)", line)
        if fence is None and opening:
            fence = (opening.group(1), opening.group(2).lower())
            prose.append("")
            continue
        if fence is not None and line.strip().startswith(fence[0]):
            fence = None
            prose.append("")
            continue
        code = (fence is not None and fence[1] in SHELL_FENCES) or (
            fence is None and re.match(r"( {4}|\t)", line) and "`" not in line)
        prose.append("" if fence is not None or code else line)
        if not code and not joined:
            continue
        if not joined:
            start = number
        joined += line.strip()
        if joined.endswith("\\"):
            joined = joined[:-1] + " "
            continue
        found.append((start, joined))
        joined = ""
    if joined:
        found.append((start, joined))
    prose = "\n".join(prose)
    for match in re.finditer(r"`([^`]+)`", prose):
        if "\n\n" not in match.group(1):
            found.append((prose[:match.start()].count("\n") + 1, match.group(1).replace("\n", " ")))
    return found


def optional_variants(line: str) -> list:
    """The line without its optional `[--flag value]` groups, and with each (nested ones too),
    an `a|b` inside a group taken as each alternative."""
    start = next((m.start() for m in OPTIONAL.finditer(line)), None)
    if start is None:
        return [line]
    depth = 0
    for end in range(start, len(line)):
        depth += {"[": 1, "]": -1}.get(line[end], 0)
        if depth == 0:
            break
    else:
        return [line]                                   # unbalanced: left to argparse to judge
    before, group, after = line[:start], line[start + 1:end], line[end + 1:]
    variants = [before + after]
    alternatives = re.search(r"(\S+)\|(\S+)", group)
    choices = ([group[:alternatives.start()] + a + group[alternatives.end():]
                for a in alternatives.group(0).split("|")] if alternatives else [group])
    for choice in choices:
        variants += [before + inner + after for inner in optional_variants(choice)]
    return [v for variant in variants for v in optional_variants(variant)]


def with_variables(tokens: list) -> list:
    """The tokens with the variables the line sets itself filled in: a loop's (`for s in 0 1;
    do`, its first value) and an assignment's (`d=runs/x;`)."""
    values, out = {}, []
    for i, token in enumerate(tokens):
        if token == "for" and i + 3 < len(tokens) and tokens[i + 2] == "in":
            values[tokens[i + 1]] = tokens[i + 3]
        assigned = re.fullmatch(r"([A-Za-z_]\w*)=(.*)", token)
        if assigned and (i == 0 or set(tokens[i - 1]) <= set("();<>|&")):
            values[assigned.group(1)] = assigned.group(2)
        out.append(re.sub(r"\$(\w+)|\$\{(\w+)\}",
                          lambda m: values.get(m.group(1) or m.group(2), m.group(0)), token))
    return out


def commands_in(line: str, where: str) -> list:
    """The `python scripts/<name>.py ...` commands of one shell line: each ends at a shell
    operator (; && | > ...) or a comment. A command with an elision (...) or a word that is
    a whole variable the line does not set ($B) is left out: what it stands for is not
    shown."""
    commands = []
    for variant in dict.fromkeys(optional_variants(line)):
        lexer = shlex.shlex(re.sub(r"^\$ ", "", variant), posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        try:
            tokens = list(lexer)
        except ValueError:                              # unbalanced quotes: not shell
            continue
        tokens = with_variables(tokens)
        for i, token in enumerate(tokens[:-1]):
            script = SCRIPT_TOKEN.fullmatch(tokens[i + 1])
            if token not in ("python", "python3") or not script:
                continue
            argv = []
            for word in tokens[i + 2:]:
                if set(word) <= set("();<>|&"):
                    if argv and argv[-1].isdigit() and set(word) & set("<>"):
                        argv.pop()                      # the 2 of 2>&1
                    break
                argv.append(word)
            if any("..." in w or "…" in w or WHOLE_VARIABLE.fullmatch(w) for w in argv):
                continue
            commands.append(Command(script.group(1), tuple(argv), where))
    return commands


def shell_commands():
    for doc in SHELL_DOCUMENTS:
        for number, line in code_lines(doc.read_text()):
            for command in commands_in(line, f"{doc.relative_to(ROOT)}:{number}"):
                yield pytest.param(command, id=f"{command.where} {command.script}")


class Parsed(BaseException):
    """Raised in place of running a script whose main parses its own arguments (no
    parse_args): a BaseException, so that no handler of the script's catches it."""


@functools.lru_cache(maxsize=None)
def loaded_script(name):
    return script_module(name)


def parse(command: Command):
    """The command's arguments through its script's argparse: its parse_args(argv), or, where
    it has none, its main(argv) stopped as soon as the parser returns."""
    module = loaded_script(command.script)
    argv = list(command.argv)
    if hasattr(module, "parse_args"):
        return module.parse_args(argv)
    parse_args = argparse.ArgumentParser.parse_args

    def stop(parser, args=None, namespace=None):
        raise Parsed(parse_args(parser, args, namespace))
    with mock.patch.object(argparse.ArgumentParser, "parse_args", stop):
        try:
            module.main(argv)
        except Parsed as parsed:
            return parsed.args[0]
    raise AssertionError(f"scripts/{command.script}.py's main returned without parsing arguments")


@pytest.mark.parametrize("command", list(shell_commands()))
def test_shell_command_parses(command, capsys):
    assert (ROOT / "scripts" / f"{command.script}.py").is_file(), \
        f"{command.where}: no scripts/{command.script}.py"
    try:
        parse(command)
    except SystemExit as e:
        if e.code not in (0, None):                      # 0: --help
            pytest.fail(f"{command.where}: scripts/{command.script}.py {shlex.join(command.argv)}"
                        f"\n{capsys.readouterr().err}", pytrace=False)


def test_the_documents_show_commands():
    assert len(list(shell_commands())) >= 10


def test_shell_commands_are_read_as_the_shell_would():
    doc = "\n".join([
        "Train with `python scripts/evolve.py --resume DIR` or:", "",
        "```bash",
        "python scripts/evolve.py --preset cpu \\",
        "    --seeds 2   # a comment --not-a-flag",
        "python scripts/evolve.py --preset cpu ... --seeds 2",
        "for s in 0 1; do python scripts/ppo.py --seed $s --out runs/p$s; done",
        "python scripts/plot.py $B",
        "X=1 time python scripts/bench.py --json b.json 2>&1 | tee log",
        "python scripts/physics_check.py --agents 512 [--substeps 4|8]",
        "```",
        "```python",
        "python scripts/not_shell.py",
        "```", "",
        "    python scripts/results.py runs/x \\",
        "        --json r.json",
        "    ... --markdown r.md",
    ])
    found = [(c.script, c.argv, c.where) for n, line in code_lines(doc)
             for c in commands_in(line, str(n))]
    assert sorted(found) == sorted([
        ("evolve", ("--resume", "DIR"), "1"),
        ("evolve", ("--preset", "cpu", "--seeds", "2"), "4"),
        ("ppo", ("--seed", "0", "--out", "runs/p0"), "7"),
        ("bench", ("--json", "b.json"), "9"),
        ("physics_check", ("--agents", "512"), "10"),
        ("physics_check", ("--agents", "512", "--substeps", "4"), "10"),
        ("physics_check", ("--agents", "512", "--substeps", "8"), "10"),
        ("results", ("runs/x", "--json", "r.json"), "16"),
    ])
