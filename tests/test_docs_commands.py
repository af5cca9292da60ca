"""The docs are true: every command line that the README, ``docs/``, the configs' comments and the docstrings show
parses (parse only: ``--print_config`` / ``--help``, nothing runs), and every section they name exists."""

from __future__ import annotations

import importlib.util
import re
import shlex
import sys
from pathlib import Path

import pytest

from clap_lightning.cli import COMMANDS, command_arguments, command_parser, main
from clap_lightning.cli_parser import TRAINER_COMMANDS

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
CONFIGS = sorted((ROOT / "configs").rglob("*.yaml"))
PYTHON = sorted(
    p
    for folder in ("clap_lightning", "callbacks", "backbones", "benchmarks", "examples")
    for p in (ROOT / folder).rglob("*.py")
)
SCRIPT = re.compile(r"^(benchmarks|examples)/\w+\.py$")
MENTION = "mention"  # a command and some of its options named in prose: the options must exist


def command_lines(path: Path) -> list[str]:
    """The command lines ``path`` shows: the lines of fenced code blocks (Markdown), the comment lines and docstring
    lines that start with ``python`` (YAML, Python), and inline code spans (in Markdown also across a line break),
    continuations joined."""
    text = re.sub(r"\\+\n[ \t]*#?[ \t]*", " ", path.read_text())  # in a docstring the continuation is \\
    lines, prose, fenced = [], [], False
    for line in text.splitlines():
        if path.suffix == ".md" and line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        stripped = line.strip().lstrip("#").strip()
        if fenced or stripped.startswith(("python ", "torchrun ", "srun ")):
            lines.append(stripped)
        elif path.suffix == ".md":
            prose.append(line)
        elif path.suffix != ".py" or '"""' not in line:
            lines += re.findall(r"`+([^`]+)`+", line)
    spans = re.findall(r"`+([^`]+)`+", "\n".join(prose))
    return lines + [" ".join(span.split()) for span in spans]


def program_and_args(line: str) -> tuple[str, list[str]] | None:
    """(``clap_lightning`` or a script's path, its arguments) of a command line; None for other programs."""
    # usage notation: [--samples 256] is an optional --samples 256
    line = re.sub(r"\[(--[^\]\[]+)\]", r"\1", line)
    try:
        tokens = shlex.split(line, comments=True)
    except ValueError:
        return None
    tokens = without_shell_variables(tokens)
    for i, token in enumerate(tokens):
        if token == "-m" and i + 1 < len(tokens) and tokens[i + 1] == "clap_lightning":
            args = until_the_next_command(tokens[i + 2 :])
            bare = len(args) == 1 and not args[0].startswith("-")
            return (MENTION if bare else "clap_lightning"), args  # a bare command name is a mention
        if SCRIPT.match(token) and i > 0 and tokens[i - 1] == "python":
            return token, until_the_next_command(tokens[i + 1 :])
    if len(tokens) > 1 and tokens[0] in {**TRAINER_COMMANDS, **COMMANDS} and tokens[1].startswith("--"):
        # prose naming a command's options: `serve --checkpoint`, `evaluate --policy replay`
        return MENTION, tokens
    return None


def without_shell_variables(tokens: list[str]) -> list[str]:
    """A shell variable as a number where it is an option's value (``--trainer.num_nodes=$NODES``), left out where
    it stands for arguments (a sweep's ``${args}``), else its name (``results/pro_${SUITE}.json``)."""
    out = []
    for token in tokens:
        if re.fullmatch(r"\$\{?\w+\}?", token):
            if out and out[-1].startswith("--") and "=" not in out[-1]:
                out.append("1")
            continue
        token = re.sub(r"(?<==)\$\{?\w+\}?$", "1", token)
        out.append(re.sub(r"\$\{?(\w+)\}?", r"\1", token))
    return out


def until_the_next_command(tokens: list[str]) -> list[str]:
    stops = [i for i, token in enumerate(tokens) if token in ("&&", "||", "|", ";")]
    return tokens[: stops[0]] if stops else tokens


def shown_commands() -> list[tuple[str, str, list[str]]]:
    found = {}
    for path in [*DOCS, *CONFIGS, *PYTHON]:
        for line in command_lines(path):
            parsed = program_and_args(line)
            if parsed is not None:
                found.setdefault((parsed[0], tuple(parsed[1])), str(path.relative_to(ROOT)))
    return [(where, program, list(args)) for (program, args), where in found.items()]


COMMAND_LINES = shown_commands()


def load_script(path: str):
    """A shown script's module: a benchmark from the ``benchmarks`` package (its siblings import it as
    ``benchmarks.<name>``), an example from its file."""
    name = Path(path).stem
    if Path(path).parent.name == "benchmarks":
        return importlib.import_module(f"benchmarks.{name}")
    spec = importlib.util.spec_from_file_location(name, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def parse_only(program: str, args: list[str]) -> None:
    """Parse ``args`` as ``program`` would, running nothing; ``--help`` / ``--print_config`` exit 0."""
    if program != "clap_lightning":
        module = load_script(program)
        if hasattr(module, "build_parser"):
            module.build_parser().parse_args(args)
        else:
            from clap_lightning.cli import function_parser

            function_parser(getattr(module, Path(program).stem), program).parse_args(args)
        return
    command, rest = args[0], args[1:]
    if command.startswith("-"):  # the top level: --help
        main(args)
        return
    if command in COMMANDS:
        _, parser = command_parser(command)
        parser.parse_args(command_arguments(command, rest))
        return
    asks_help = any(a in ("--help", "-h") or a.split("=")[0].endswith(".help") for a in rest)
    main([command, *rest] if asks_help or "--print_config" in rest else [command, *rest, "--print_config"])


def without_placeholders(args: list[str], mention: bool) -> list[str]:
    """``args`` less the options whose value is a placeholder (``--demos …``; in a mention also ``--port PORT``)."""
    placeholder = r"…|\.\.\.|[A-Z][A-Z_]*" if mention else r"…|\.\.\."
    out = []
    for arg in args:
        if re.fullmatch(placeholder, arg) and out and out[-1].startswith("--"):
            out.pop()
        else:
            out.append(arg)
    return out


def options_of(command: str, capsys) -> set[str]:
    """The options a command's ``--help`` lists."""
    with pytest.raises(SystemExit):
        main([command, "--help"])
    return set(re.findall(r"--[\w.-]+", capsys.readouterr().out))


def test_the_docs_show_every_kind_of_command():
    programs = {program for _, program, _ in COMMAND_LINES}
    commands = {args[0] for _, program, args in COMMAND_LINES if program == "clap_lightning"}
    assert {"fit", "validate", "evaluate", "compare", "serve", "bench", "export", "show-data"} <= commands
    assert "benchmarks/bench_logits.py" in programs and "examples/robot_client.py" in programs
    assert len(COMMAND_LINES) > 60


@pytest.mark.parametrize(
    ("where", "program", "args"),
    COMMAND_LINES,
    ids=[f"{w}:{' '.join([p, *a])[:90]}" for w, p, a in COMMAND_LINES],
)
def test_a_shown_command_parses(where, program, args, capsys):
    if program == MENTION:
        # `serve --checkpoint`: the command exists and each option named is one of its own (or a nested one's)
        assert args and args[0] in {**TRAINER_COMMANDS, **COMMANDS}, f"{where}: no command {args[:1]}"
        options = options_of(args[0], capsys)
        for flag in (a.split("=")[0] for a in args[1:] if a.startswith("--")):
            parts = flag.split(".")
            prefixes = {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
            assert prefixes & options, f"{where}: `{' '.join(args)}` names {flag}, not an option of {args[0]}"
    shown, args = args, without_placeholders(args, mention=program == MENTION)
    try:
        parse_only("clap_lightning" if program == MENTION else program, args)
    except SystemExit as exit_:
        err = capsys.readouterr().err
        # a mention, or a template (`--config ...`), may leave out what the command requires or an option's value
        partial = program == MENTION or shown != args
        incomplete = partial and re.search(r"arguments are required|expected one argument", err)
        assert exit_.code in (0, None) or incomplete, f"{where}: {program} {' '.join(args)}\n{err}"
    assert "deprecated" not in capsys.readouterr().err, (
        f"{where}: {' '.join(args)} uses a deprecated spelling"
    )


def github_anchor(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def headings(path: Path) -> list[str]:
    out, fenced = [], False
    for line in path.read_text().splitlines():
        fenced ^= line.lstrip().startswith("```")
        if not fenced and re.match(r"#+ ", line):
            out.append(line.lstrip("#").strip())
    return out


def section_references() -> list[tuple[str, Path, str]]:
    """(where, document, section) of every section named by title (``README, "Serve"``) or by anchor
    (``docs/architecture.md#serving``) in the docs, the configs and the Python files."""
    found = []
    for path in [*DOCS, *CONFIGS, *PYTHON]:
        text = path.read_text()
        where = str(path.relative_to(ROOT))
        titled = r"\b(README(?:\.md)?|(?:docs/)?\w+\.md),?:?[ \t]*(?:\n[ \t]*#?[ \t]*)?\"([^\"\n]+)\""
        for document, title in re.findall(titled, text):
            found.append((where, resolve(path, document), title))
        for document, anchor in re.findall(r"([\w./-]*\.md)#([\w-]+)", text):
            found.append((where, resolve(path, document), "#" + anchor))
    return found


def resolve(source: Path, document: str) -> Path:
    """The file a reference names: beside the naming file, else from the repository root (``README`` is the
    README.md)."""
    for candidate in (source.parent / document, ROOT / document, ROOT / f"{document}.md"):
        if candidate.is_file():
            return candidate.resolve()
    return source.parent / document


REFERENCES = section_references()


def test_sections_are_named_in_configs_and_docs():
    wheres = {where.split("/")[0] for where, _, _ in REFERENCES}
    assert {"configs", "docs", "README.md"} <= wheres


@pytest.mark.parametrize(
    ("where", "document", "section"), REFERENCES, ids=[f"{w}->{s}" for w, _, s in REFERENCES]
)
def test_a_named_section_exists(where, document, section):
    assert document.is_file(), f"{where} names {document.relative_to(ROOT)}, which does not exist"
    titles = headings(document)
    known = {"#" + github_anchor(t) for t in titles} if section.startswith("#") else set(titles)
    assert section in known, f"{where} names {document.name} {section!r}; its sections: {titles}"
