"""The command line's shared parts: its program name, the trainer commands it offers, and a user's mistake said
in one line (the option meant; the traceback behind ``CLAP_LIGHTNING_DEBUG=1``)."""

from __future__ import annotations

import difflib
import os
import re
import sys

PROG = "python -m clap_lightning"
DEBUG_ENV = "CLAP_LIGHTNING_DEBUG"  # set to 1: user errors raise with their traceback instead of one line

# Lightning's `test` and `predict` are not offered: the module has no test or predict step (its offline metrics
# are the validation metrics: `validate --data.val_source ...`; its predictions are `Policy.act`).
TRAINER_COMMANDS: dict[str, str] = {
    "fit": "train a model on demonstrations (LightningCLI: --config, --print_config, dotted overrides)",
    "validate": "the offline validation metrics of a checkpoint (--ckpt_path) on the validation data",
}


def checkpoint_spelling(args: list[str], canonical: str) -> list[str]:
    """``args`` with the checkpoint option spelt ``canonical``: the plain commands take ``--checkpoint``, Lightning's
    ``fit`` / ``validate`` take ``--ckpt_path``, and each accepts the other's spelling."""
    out = []
    for arg in args:
        name, eq, value = arg.partition("=")
        out.append(f"{canonical}{eq}{value}" if name in ("--checkpoint", "--ckpt_path") else arg)
    return out


def check_before_print_config(parser, argv: list[str]) -> None:
    """``--print_config`` prints before jsonargparse checks the config: with it, parse ``argv`` without it first,
    so that a config missing required keys fails as the command itself would."""
    if any(a.split("=")[0] == "--print_config" for a in argv):
        parser.parse_args([a for a in argv if a.split("=")[0] != "--print_config"])


def close_match(word: str, options) -> str | None:
    """The option nearest to a misspelt ``word`` (``--data.batchsize`` → ``--data.batch_size``), if any is near."""
    matches = difflib.get_close_matches(word, list(options), n=1, cutoff=0.75)
    return matches[0] if matches else None


class OneLineErrors:
    """A jsonargparse parser mixin: a parse error is one line naming the bad key and, for a misspelt one, the
    option meant, instead of the usage dump (which ``CLAP_LIGHTNING_DEBUG=1`` brings back)."""

    spellings: tuple[str, ...] = ()
    """Other option names the command accepts (made canonical before parsing), offered as a misspelling's match."""

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error or os.environ.get(DEBUG_ENV):
            return super().error(message, ex)  # nested parses raise; debugging wants the whole story
        parser = getattr(ex, "subcommand_parser", None) or self
        options = [s for action in parser._actions for s in action.option_strings if s.startswith("--")]
        options += list(parser.spellings) if isinstance(parser, OneLineErrors) else []
        hint = ""
        for word in re.findall(
            r"(?<![\w-])--?[A-Za-z_][\w.]*|(?<=['\"])[A-Za-z_][\w]*\.[\w.]+(?=['\"])", message
        ):
            key = "--" + word.lstrip("-")
            match = None if key in options else close_match(key, options)
            if match:
                hint = f"; did you mean {match}?"
                break
        text = " ".join(message.split())
        text = text if len(text) <= 400 else text[:400] + " ..."
        prog = parser.prog.replace(" [options]", "")
        sys.stderr.write(f"{prog}: error: {text}{hint} ({prog} --help lists the options)\n")
        self.exit(2)


def is_user_error(error: BaseException) -> bool:
    """Errors of what the user gave (a value, a file, a config) rather than of this code."""
    from lightning_fabric.utilities.exceptions import MisconfigurationException

    return isinstance(error, ValueError | OSError | MisconfigurationException)
