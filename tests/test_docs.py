"""Docs that stay true: every shell command in README.md and docs/*.md that runs flappy-dist or
make names a subcommand, flags and make targets that exist (parsed, never run), and every
relative link points to a file that exists."""

import argparse
import pathlib
import re
import shlex

import pytest

from flappy_dist.cli.main import build_parser

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PROGRAMS = ("flappy-dist", ".venv/bin/flappy-dist")
SEPARATORS = {"|", "||", "&&", ";", ">", ">>", "2>", "2>&1", "&", "<"}
FENCE = re.compile(r"^```(\w*)\s*$")
INLINE = re.compile(r"`([^`\n]+)`")
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def commands(text: str) -> list[tuple[int, str]]:
    """(line number, command) of every line in a shell code block and every inline code span
    that starts with a program of PROGRAMS or with make; continued lines joined, prompts and
    trailing comments dropped."""
    found, block, shell, pending, start = [], False, False, "", 0
    for number, line in enumerate(text.splitlines(), 1):
        fence = FENCE.match(line.strip())
        if fence:  # a block opens, or the open one closes
            block = not block
            shell = block and fence.group(1) in ("", "bash", "sh", "shell", "console")
            continue
        spans = [line] if shell else [] if block else INLINE.findall(line)
        for span in spans:
            start = start if pending else number
            span = pending + span.strip().removeprefix("$ ")
            pending = ""
            if shell and span.endswith("\\"):
                pending = span[:-1] + " "
                continue
            for part in re.split(r"\s(?:&&|\|\||;|\|)\s", span):
                part = part.strip().lstrip("(")
                program = part.split()[0] if part.split() else ""
                if (program in PROGRAMS or program == "make") and " " in part or part == "make":
                    found.append((start, part))
    return found


def words(command: str) -> list[str]:
    """The command's words up to a redirection or a comment."""
    try:
        tokens = shlex.split(command, comments=True)
    except ValueError:  # an unbalanced quote in prose: the span is not a command
        return []
    for i, token in enumerate(tokens):
        if token in SEPARATORS or token.startswith((">", "2>")):
            return tokens[:i]
    return tokens


def subparsers(parser: argparse.ArgumentParser) -> dict:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return {}


def check_flappy_dist(tokens: list[str]) -> str | None:
    """What is wrong with ``flappy-dist ARGS`` (tokens after the program), or None."""
    parser, path = build_parser(), ["flappy-dist"]
    rest = list(tokens)
    while subparsers(parser):
        names = subparsers(parser)
        word = next((t for t in rest if not t.startswith("-")), None)
        if word is None:
            return None if "--help" in rest or "--version" in rest else f"no subcommand of {path}"
        if word not in names:
            if word.isupper() or word in ("...", "COMMAND", "TARGET"):  # a placeholder
                return None
            return f"{' '.join(path)} has no subcommand {word!r}"
        rest = rest[rest.index(word) + 1 :]
        parser, path = names[word], [*path, word]
    known = set(parser._option_string_actions)
    for token in rest:
        if token.startswith("-") and not re.fullmatch(r"-\d.*", token):
            flag = token.split("=", 1)[0]
            if flag not in known:
                return f"{' '.join(path)} has no flag {flag}"
    return None


def make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([a-z0-9][a-z0-9-]*):", text, re.MULTILINE))


def check_make(tokens: list[str], targets: set[str]) -> str | None:
    for token in tokens:
        if "=" in token or token.startswith("-") or token.isupper():
            continue  # a variable, a flag of make, or a placeholder
        if token not in targets:
            return f"the Makefile has no target {token!r}"
    return None


def problems(path: pathlib.Path, targets: set[str], root: pathlib.Path = ROOT) -> list[str]:
    """What is wrong in the page ``path`` (named relative to ``root``)."""
    text = path.read_text()
    found = []
    for number, command in commands(text):
        tokens = words(command)
        if not tokens:
            continue
        if tokens[0] == "make":
            problem = check_make(tokens[1:], targets)
        else:
            problem = check_flappy_dist(tokens[1:])
        if problem:
            found.append(f"{path.relative_to(root)}:{number}: `{command}`: {problem}")
    for number, line in enumerate(text.splitlines(), 1):
        for target in LINK.findall(line):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue  # a URL, a mail address, or an anchor in the same page
            linked = (path.parent / target.split("#", 1)[0]).resolve()
            if not linked.exists():
                found.append(f"{path.relative_to(root)}:{number}: link to {target}: no such file")
    return found


@pytest.mark.parametrize("path", DOCS, ids=[str(p.relative_to(ROOT)) for p in DOCS])
def test_every_command_and_link_in_the_docs_exists(path):
    assert not problems(path, make_targets()), "\n".join(problems(path, make_targets()))


def test_a_misspelt_flag_a_missing_target_and_a_broken_link_are_found(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "Run `flappy-dist run --minutes 5 --final-candidate 2` or\n"
        "```bash\n"
        ".venv/bin/flappy-dist eval --checkpoint RUN_DIR \\\n"
        "  --stepz 1000 --json > out.json\n"
        "make tset\n"
        "make run MINUTES=60 && flappy-dist bench lerner --json\n"
        "```\n"
        "See [the guide](nowhere.md) and [the README](README.md#quick-start).\n"
    )
    (tmp_path / "README.md").write_text("")
    found = problems(page, make_targets(), tmp_path)
    assert [f.split(": ", 1)[0] for f in found] == [
        "page.md:1",
        "page.md:3",
        "page.md:5",
        "page.md:6",
        "page.md:8",
    ], found
    assert "run has no flag --final-candidate" in found[0]
    assert "eval has no flag --stepz" in found[1]
    assert "no target 'tset'" in found[2]
    assert "bench has no subcommand 'lerner'" in found[3]
    assert "link to nowhere.md: no such file" in found[4]
