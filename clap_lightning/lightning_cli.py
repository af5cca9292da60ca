"""The Lightning CLI: ``fit`` / ``validate`` with the model, its plugins and the data configured in YAML files that
may build on one another (``config:``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import lightning.pytorch as pl
import yaml
from jsonargparse import ActionConfigFile
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback

from clap_lightning.cli_parser import (
    PROG,
    TRAINER_COMMANDS,
    OneLineErrors,
    check_before_print_config,
    checkpoint_spelling,
)
from clap_lightning.data.datamodule import ActionChunkDataModule
from clap_lightning.module import VLAModule


class LoggedConfigCallback(SaveConfigCallback):
    """Saves ``config.yaml`` beside the logs and sends the resolved config to the logger (the W&B run config)."""

    def save_config(self, trainer, pl_module, stage: str) -> None:
        if trainer.logger is not None:
            trainer.logger.log_hyperparams(self.config.as_dict())


def config_files(path: str | os.PathLike) -> list[Path]:
    """The files ``--config path`` applies, in order: those it builds on, then itself. A config file names the files
    it builds on under ``config:`` (one path or a list, relative to its own folder; they may build on others)."""
    path = Path(path)

    def visit(file: Path, chain: tuple[Path, ...]) -> list[Path]:
        if file.resolve() in chain:
            cycle = " -> ".join(map(str, (*chain, file.resolve())))
            raise TypeError(f"config files that build on each other in a circle: {cycle}")
        try:
            text = yaml.safe_load(file.read_text())
        except (OSError, yaml.YAMLError):
            return [file]  # not a readable YAML file: jsonargparse says what is wrong with it
        bases = text.get("config") if isinstance(text, dict) else None
        out = []
        for base in [bases] if isinstance(bases, str) else bases or []:
            target = file.parent / base
            if not target.is_file():
                raise TypeError(
                    f"{file}: config: {base!r} does not exist (paths are relative to {file.parent})"
                )
            out += visit(target, (*chain, file.resolve()))
        return [*out, file]

    return visit(path, ()) if os.path.isfile(path) else [path]  # else a config string, or a missing file


class ComposedConfigFile(ActionConfigFile):
    """``--config FILE``, where FILE may build on other config files (``config: [base.yaml, overlay.yaml]``,
    :func:`config_files`): they are applied first, as ``--config base.yaml --config overlay.yaml --config FILE``
    would apply them, so FILE's own keys override theirs one by one. (jsonargparse by itself applies one path given
    there, not a list, and a section the including file writes then replaces the included file's whole section:
    ``trainer: {max_steps: 100}`` would drop every other trainer setting of the file it builds on.)"""

    @staticmethod
    def apply_config(parser, cfg, dest, value) -> None:
        *bases, _ = config_files(value) if isinstance(value, str) else [value]
        for base in bases:
            ActionConfigFile.apply_config(parser, cfg, dest, str(base))
        applied = list(cfg[dest]) if bases else []
        ActionConfigFile.apply_config(parser, cfg, dest, value)
        if bases:  # the files applied, not the raw `config:` entries jsonargparse keeps from FILE
            cfg[dest] = [*applied, cfg[dest][-1]]


class ClapArgumentParser(OneLineErrors, LightningArgumentParser):
    """Lightning's parser, its errors in one line with the option meant (``cli_parser.OneLineErrors``)."""


class ClapLightningCLI(LightningCLI):
    """LightningCLI with this project's defaults (seeded, config saved beside the logs), offering only the
    trainer commands the module implements (``cli_parser.TRAINER_COMMANDS``)."""

    @staticmethod
    def subcommands() -> dict[str, set[str]]:
        return {name: skip for name, skip in LightningCLI.subcommands().items() if name in TRAINER_COMMANDS}

    def init_parser(self, **kwargs) -> LightningArgumentParser:
        """Lightning's parser, its ``--config`` a :class:`ComposedConfigFile`."""
        kwargs.setdefault("dump_header", [f"lightning.pytorch=={pl.__version__}"])
        parser = self.parser_class(**kwargs)
        parser.add_argument(
            "-c",
            "--config",
            action=ComposedConfigFile,
            help="a YAML config file (repeat it to layer files; a file names those it builds on under `config:`)",
        )
        return parser

    def _add_subcommands(self, parser, **kwargs) -> None:
        super()._add_subcommands(parser, **kwargs)
        for name, subcommand_parser in self._subcommand_parsers.items():
            subcommand_parser.prog = f"{PROG} {name}"  # what users type, not "... [options] fit"

    def parse_arguments(self, parser, args) -> None:
        if args is not None and not isinstance(args, list):
            return super().parse_arguments(parser, args)  # a dict or Namespace, from Python
        argv = checkpoint_spelling(sys.argv[1:] if args is None else args, "--ckpt_path")
        check_before_print_config(parser, argv)
        self.config = parser.parse_args(argv)

    def add_arguments_to_parser(self, parser) -> None:
        parser.set_defaults({"trainer.log_every_n_steps": 10})

    def before_instantiate_classes(self) -> None:
        # Bad data must fail before the model is built: a hub download of the backbone takes minutes.
        check_data_sources(self.config[self.subcommand] if self.subcommand else self.config)

    def before_fit(self) -> None:
        from clap_lightning.resume import check_ckpt_path

        check_ckpt_path(self.config[self.subcommand].get("ckpt_path"), self.trainer)

    before_validate = before_test = before_predict = before_fit


def check_data_sources(config) -> None:
    """Build ``data.source`` and ``data.val_source`` alone from the parsed config and run their ``check()``
    (files exist, keys present), raising what they raise. (Whether their actions fit the representation's bins is
    the datamodule's check, before it records any demo: ``ActionChunkDataModule.check_action_grid``.)"""
    from jsonargparse import ArgumentParser

    from clap_lightning.data.source import EpisodeSource

    def build(key: str, value) -> EpisodeSource:
        parser = ArgumentParser(exit_on_error=False)
        parser.add_argument(f"--{key}", type=EpisodeSource)
        value = value.as_dict() if hasattr(value, "as_dict") else value
        return parser.instantiate_classes(parser.parse_object({key: value}))[key]

    data = config.get("data")
    for key in ("source", "val_source"):
        source = data.get(key) if data is not None else None
        if source is None:
            continue
        build(key, source).check()


def build_cli(args: list[str] | None = None, run: bool = True) -> ClapLightningCLI:
    from clap_lightning.console import quiet_lightning

    # Tokenizers' own threads fight DataLoader workers for the few cores.
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    quiet_lightning()
    return ClapLightningCLI(
        VLAModule,
        ActionChunkDataModule,
        seed_everything_default=0,
        save_config_callback=LoggedConfigCallback,
        save_config_kwargs={"overwrite": True},
        parser_class=ClapArgumentParser,
        parser_kwargs={"prog": PROG},
        args=args,
        run=run,
        auto_configure_optimizers=False,
    )


def run_lightning_cli(args: list[str] | None) -> None:
    """Run a trainer command; a job stopped by SIGTERM exits with 143 (128 + SIGTERM), not 0, so a scheduler sees
    it was cut short. Lightning turns SIGTERM into a stop after the current batch (its SignalConnector), and a
    ``ModelCheckpoint`` with ``save_on_exception: true`` (``configs/examples/resumable_fit.yaml``) saves then."""
    import signal

    from lightning.pytorch.utilities.exceptions import SIGTERMException

    try:
        build_cli(args)
    except SIGTERMException:
        print(
            "clap_lightning: stopped by SIGTERM after the current batch; with save_on_exception: true on a "
            "ModelCheckpoint its checkpoint is saved: run the same command with --ckpt_path last to resume",
            file=sys.stderr,
        )
        raise SystemExit(128 + signal.SIGTERM) from None
