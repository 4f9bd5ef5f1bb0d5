"""Every ``dtd-*`` command shown in the docs parses with that command's own argparse parser.

The code blocks of README.md, docs/**/*.md and the two READMEs that docs/ includes
(models/README.md, benchmarks/README.md) are scanned for lines that start with a console script
of ``[project.scripts]`` (also after ``$ ``, across ``\\`` continuations). Each is tokenised with
shlex and handed to the script's ``build_parser().parse_args`` -- nothing is run -- so a flag the
CLI does not have, or a value outside its choices, fails the test with the file and line.

Conventions the docs may use inside a command: ``# comments``, ``[optional]`` brackets (kept,
brackets dropped; ``[a|b]`` keeps ``a``), ``...`` for "more arguments" (dropped, or a stand-in value
after an option that takes one), and a pipe, ``&&``, ``;`` or redirection after the command.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

from dtd_runtime.errors import DTDError

ROOT = Path(__file__).resolve().parents[1]

#: console script -> module with its build_parser() (pyproject.toml [project.scripts])
PARSERS = {
    "dtd-infer": "dtd_runtime.cli.infer",
    "dtd-eval": "dtd_runtime.cli.eval",
    "dtd-bench": "dtd_runtime.cli.bench",
    "dtd-batch": "dtd_runtime.cli.batch",
    "dtd-export": "export.cli",
    "dtd-train": "export.train_cli",
}
SEPARATORS = {"|", "||", "&&", ";", ">", ">>", "2>", "2>&1", "&"}
PLACEHOLDER = "..."


@dataclass(frozen=True)
class Command:
    path: str
    line: int
    text: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.text}"


def doc_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "models" / "README.md", ROOT / "benchmarks" / "README.md"]
    files += sorted((ROOT / "docs").rglob("*.md"))
    return [f for f in files if f.is_file()]


def code_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line inside a fenced or an indented code block."""
    out, fence, prev_blank = [], None, True
    indented = False
    for n, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if fence is not None:
            if stripped.startswith(fence):
                fence = None
            else:
                out.append((n, line))
            continue
        m = re.match(r"\s*(`{3,}|~{3,})", line)
        if m:
            fence = m.group(1)
            continue
        if line.startswith("    ") and (prev_blank or indented) and stripped:
            indented = True
            out.append((n, line))
        elif stripped:
            indented = False
        prev_blank = not stripped
    return out


def find_commands(text: str, path: str = "<text>") -> list[Command]:
    """The ``dtd-*`` commands in the code blocks of ``text``, continuations joined."""
    commands: list[Command] = []
    lines = code_lines(text)
    i = 0
    while i < len(lines):
        n, line = lines[i]
        s = line.strip()
        if s.startswith("$ "):
            s = s[2:].lstrip()
        if s.split(" ", 1)[0] in PARSERS:
            while s.endswith("\\") and i + 1 < len(lines) and lines[i + 1][0] == lines[i][0] + 1:
                i += 1
                s = s[:-1].rstrip() + " " + lines[i][1].strip()
            commands.append(Command(path, n, s))
        i += 1
    return commands


def _unbracket(s: str) -> str:
    """``[--doffs 0]`` -> ``--doffs 0``; ``[--precision bf16|bf16-encoder]`` -> ``--precision bf16``."""
    prev = None
    while prev != s:
        prev = s
        s = re.sub(r"\[([^\[\]]*)\]", lambda m: m.group(1).split("|")[0], s)
    return s


def tokens(command: str, parser: argparse.ArgumentParser) -> list[str]:
    """The argv of ``command`` (without the script name), as the shell and the docs' conventions give it."""
    words = shlex.split(_unbracket(command), comments=True)
    for k, w in enumerate(words):
        if w in SEPARATORS:
            words = words[:k]
            break
    args: list[str] = []
    for w in words[1:]:
        if w == PLACEHOLDER:
            action = parser._option_string_actions.get(args[-1]) if args else None
            if action is not None and action.nargs != 0:
                args.append("PLACEHOLDER")  # "--dino-weights ...": a value stands here
            continue  # "dtd-export ... -o x": the rest of the arguments
        args.append(w)
    return args


def parser_for(script: str) -> argparse.ArgumentParser:
    module = importlib.import_module(PARSERS[script])
    return module.build_parser()


def check(command: str) -> str | None:
    """None when ``command`` parses; else the parser's error message (SystemExit or UsageError)."""
    script = command.split(" ", 1)[0]
    parser = parser_for(script)
    argv = tokens(command, parser)
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args(argv)
        except SystemExit as e:  # argparse's own error(): usage on stderr, exit 2
            if e.code not in (0, None):
                return err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else f"exit {e.code}"
        except DTDError as e:  # the CLIs' parsers raise UsageError from error() (dtd_runtime.cli.common)
            return f"{type(e).__name__}: {e}"
    return None


def all_commands() -> list[Command]:
    found = []
    for f in doc_files():
        found += find_commands(f.read_text(encoding="utf-8"), str(f.relative_to(ROOT)))
    return found


COMMANDS = all_commands()


def test_the_docs_show_commands_of_every_cli():
    shown = {c.text.split(" ", 1)[0] for c in COMMANDS}
    assert shown == set(PARSERS), f"no command shown for {set(PARSERS) - shown}"
    assert len(COMMANDS) >= 30


def test_scripts_match_pyproject():
    text = (ROOT / "pyproject.toml").read_text()
    block = text.split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    scripts = dict(re.findall(r'^(dtd-[a-z]+) = "([\w.]+):main"', block, re.M))
    assert scripts == PARSERS


@pytest.mark.parametrize("command", COMMANDS, ids=str)
def test_doc_command_parses(command):
    error = check(command.text)
    assert error is None, f"{command}\n  -> {error}"


# the checker itself: a wrong flag or value in a doc line must fail it
WRONG = [
    "dtd-infer left.png right.png --frobnicate",
    "dtd-infer left.png right.png --backend tpu",
    "dtd-eval --data DIR --aggregation median",
    "dtd-bench --model dtd.onnx --precision fp8",
    "dtd-export --dino-weights d.pth --quantize int4 -o x.onnx",
    "dtd-train --data DIR --arch vitl16",
    "$ dtd-infer --demo --no-such-flag   # a comment",
    "dtd-infer left.png right.png \\\n    --calib c.yml [--crop-bottm 0.2]",
]


@pytest.mark.parametrize("line", WRONG)
def test_a_wrong_flag_or_choice_fails(line):
    (command,) = find_commands(f"```\n{line}\n```\n")
    assert check(command.text) is not None, f"{line!r} parsed, but should not"


def test_conventions():
    md = """text `dtd-infer --not-in-a-code-block`

    $ dtd-infer l.png r.png --focal 721.5 --baseline 0.54 [--doffs 0] --save npy,depth   # comment [x]
    dtd-export --dino-weights ... --quantize int8 [--calibration-images DIR] -o dtd.onnx
    dtd-export ... --quantize nncf-int8 -o dtd.onnx | tee log
    dtd-infer --bag in.bag --left-topic /l --right-topic /r \\
              --out-bag out.bag

```bash
dtd-eval --backend sgm --data DIR && echo done
```
"""
    commands = find_commands(md)
    assert [c.line for c in commands] == [3, 4, 5, 6, 10]
    assert commands[3].text.endswith("--out-bag out.bag")
    for c in commands:
        assert check(c.text) is None, c
    assert tokens(commands[1].text, parser_for("dtd-export"))[:2] == ["--dino-weights", "PLACEHOLDER"]
