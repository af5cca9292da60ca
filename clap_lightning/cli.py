"""Command-line entry point: Lightning's trainer subcommands plus a small table of plain-function commands."""

from __future__ import annotations

import functools
import importlib
import inspect
import os
import sys

from clap_lightning.cli_parser import (
    DEBUG_ENV,
    PROG,
    TRAINER_COMMANDS,
    OneLineErrors,
    check_before_print_config,
    checkpoint_spelling,
    close_match,
    is_user_error,
)

# Plain-function commands, parsed by jsonargparse from their signatures (docstrings become --help), with the one
# line the top-level --help shows. Imported lazily so that `fit` never pays for the simulator or the server.
COMMANDS: dict[str, tuple[str, str]] = {
    "evaluate": (
        "clap_lightning.commands.evaluate:evaluate",
        "closed-loop success of a checkpoint (or the expert, or a replay) on LIBERO / LIBERO-PRO",
    ),
    "compare": (
        "clap_lightning.commands.compare:compare",
        "two evaluate results files, paired episode by episode",
    ),
    "record": ("clap_lightning.commands.record:record", "scripted-expert demonstrations recorded in LIBERO"),
    "make-tiny-model": (
        "clap_lightning.commands.make_tiny_model:make_tiny_model",
        "a tiny random Qwen3.5-architecture model folder, built offline",
    ),
    "serve": (
        "clap_lightning.commands.serve:serve",
        "a trained policy over HTTP (and openpi's websocket protocol)",
    ),
    "bench": ("clap_lightning.commands.bench:bench", "a checkpoint's decoding latency, each decoding path"),
    "export": (
        "clap_lightning.commands.export:export",
        "a checkpoint as a Hugging Face folder with a model card",
    ),
    "show-data": (
        "clap_lightning.commands.show_data:show_data",
        "training samples as the model sees them (HTML)",
    ),
}


def _load(target: str):
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def usage() -> str:
    """The top-level ``--help``: every command with one line."""
    rows = {**TRAINER_COMMANDS, **{name: summary for name, (_, summary) in COMMANDS.items()}}
    width = max(map(len, rows))
    lines = [f"usage: {PROG} COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {summary}" for name, summary in rows.items()]
    lines += [
        "",
        f"{PROG} COMMAND --help lists a command's options; {DEBUG_ENV}=1 shows tracebacks of errors.",
    ]
    return "\n".join(lines)


@functools.cache
def _parser_class():
    from jsonargparse import ArgumentParser  # imported on first use: the top-level --help stays instant

    return type("CommandParser", (OneLineErrors, ArgumentParser), {})


def function_parser(function, prog: str):
    """The jsonargparse parser of a plain function (a command, a benchmark script): its signature as options, its
    docstring as ``--help``, ``--config`` a YAML file of the options unless the function takes ``config``."""
    from jsonargparse import ActionConfigFile

    doc = (inspect.getdoc(function) or "").split("\n\n")[0]
    parser = _parser_class()(prog=prog, description=doc)
    if "config" not in inspect.signature(function).parameters:
        parser.add_argument("--config", action=ActionConfigFile, help="a YAML file of these options")
    parser.add_function_arguments(
        function, as_group=False, as_positional=False, fail_untyped=True, sub_configs=True
    )
    return parser


# evaluate's selection options also spelt flat: --suites is --selection.suites, ...
FLAT_SELECTION = {
    f"--{name}": f"--selection.{name}" for name in ("suites", "task_ids", "episodes_per_task", "init_states")
}


def command_parser(command: str):
    """(function, parser) of a plain command: the parser reads its options without running anything."""
    function = _load(COMMANDS[command][0])
    parser = function_parser(function, f"{PROG} {command}")
    if command == "evaluate":
        parser.spellings = tuple(FLAT_SELECTION)
    return function, parser


def command_arguments(command: str, args: list[str]) -> list[str]:
    """``args`` with the accepted other spellings made canonical: ``--ckpt_path`` for ``--checkpoint``; for
    ``evaluate`` the flat ``--suites`` etc. for ``--selection.suites`` etc.; for ``show-data`` repeated
    ``--config FILE`` (as ``fit`` takes them) and the deprecated ``--configs``."""
    if command == "evaluate":
        args = [
            FLAT_SELECTION.get(name, name) + eq + value
            for name, eq, value in (a.partition("=") for a in args)
        ]
    out, configs = [], []
    pending = None
    for arg in args if command == "show-data" else checkpoint_spelling(args, "--checkpoint"):
        if pending is not None:
            configs += _as_list(arg) if pending == "--configs" else [arg]
            pending = None
            continue
        name, eq, value = arg.partition("=")
        if command == "show-data" and name in ("--config", "--configs"):
            if name == "--configs":
                sys.stderr.write(
                    f"{PROG} show-data: --configs is deprecated; give each file as --config FILE, as for fit\n"
                )
            if eq:
                configs += _as_list(value) if name == "--configs" else [value]
            else:
                pending = name
        else:
            out.append(arg)
    if pending is not None:
        out.append("--config")  # no value: let the parser say so
    if configs:
        out.append(f"--config=[{', '.join(configs)}]")
    return out


def _as_list(value: str) -> list[str]:
    value = value.strip()
    if value.startswith("[") and value.endswith("]"):
        return [v.strip() for v in value[1:-1].split(",") if v.strip()]
    return [value]


def run_command(command: str, args: list[str]):
    function, parser = command_parser(command)
    args = command_arguments(command, args)
    check_before_print_config(parser, args)
    config = parser.parse_args(args)
    init = parser.instantiate_classes(config)
    if "config" not in inspect.signature(function).parameters:
        init.pop("config", None)
    return function(**init)


def main(argv: list[str] | None = None) -> None:
    """Run one command; a truncated or corrupt input file (``UnreadableFileError``) ends it with one line naming
    the file, not the reading library's traceback."""
    from clap_lightning.unreadable import UnreadableFileError

    try:
        _main(argv)
    except UnreadableFileError as error:
        command = next(iter(sys.argv[1:2] if argv is None else argv[:1]), "")
        raise SystemExit(f"clap_lightning {command}: error: {error}") from None


def _main(argv: list[str] | None) -> None:
    from_command_line = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return
    if argv[0] in COMMANDS:
        run_command(argv[0], argv[1:])
        return
    if argv[0] not in TRAINER_COMMANDS:
        known = [*TRAINER_COMMANDS, *COMMANDS]
        match = close_match(argv[0], known)
        hint = f"did you mean {match!r}? " if match else ""
        raise SystemExit(
            f"{PROG}: unknown command {argv[0]!r}; {hint}known commands: {', '.join(known)} ({PROG} --help)"
        )
    from clap_lightning.lightning_cli import run_lightning_cli

    run_lightning_cli(None if from_command_line else argv)  # None: LightningCLI reads sys.argv itself


def console_main(argv: list[str] | None = None) -> None:
    """``python -m clap_lightning``: :func:`main`, with a user error said in one line (what, where, the fix, as
    the error itself words it) instead of a traceback; ``CLAP_LIGHTNING_DEBUG=1`` raises it as it is."""
    try:
        main(argv)
    except Exception as error:
        if os.environ.get(DEBUG_ENV) or not is_user_error(error):
            raise
        args = sys.argv[1:] if argv is None else argv
        command = f" {args[0]}" if args and not args[0].startswith("-") else ""
        text = " ".join(str(error).split()) or type(error).__name__
        sys.stderr.write(f"{PROG}{command}: error: {text} ({DEBUG_ENV}=1 shows the traceback)\n")
        raise SystemExit(1) from None
