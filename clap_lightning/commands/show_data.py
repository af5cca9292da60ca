"""``python -m clap_lightning show-data --config CONFIG``: training samples as the model sees them, in one
HTML page (``clap_lightning.data.show``)."""

from __future__ import annotations

from pathlib import Path


def show_data(
    config: list[str],
    output: str = "show_data.html",
    samples: int = 8,
    split: str = "train",
    seed: int = 0,
    overrides: list[str] | None = None,
) -> str:
    """Render training samples as the model sees them into one HTML page.

    Args:
        config: the fit config file(s), as given to ``fit --config`` (repeat ``--config FILE``; later ones
            override earlier ones).
        output: the HTML file to write (images embedded).
        samples: how many samples (drawn at random with ``seed``).
        split: ``train`` (with the training augmentation and masking) or ``val``.
        seed: which samples, and their augmentation and masking.
        overrides: further ``fit`` arguments, e.g. ``["--data.batch_size=2"]``.

    Returns:
        The written page's path.
    """
    if split not in ("train", "val"):
        raise ValueError(f"show-data --split must be train or val, got {split!r}")
    if samples < 1:
        raise ValueError(f"show-data --samples must be >= 1, got {samples}")
    for file in config:
        if not Path(file).is_file():
            raise FileNotFoundError(f"show-data --config: {file!r} does not exist")
    from clap_lightning.data.show import render_page, samples_as_the_model_sees_them
    from clap_lightning.lightning_cli import build_cli

    args = [a for file in config for a in ("--config", file)] + list(overrides or [])
    cli = build_cli(args, run=False)  # the config's model and data, no training
    rows = samples_as_the_model_sees_them(cli.model, cli.datamodule, samples, split, seed)
    page = render_page(rows, f"{len(rows)} {split} samples of {', '.join(config)}")
    path = Path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page)
    print(f"show-data: {len(rows)} samples -> {path}")
    return str(path)
