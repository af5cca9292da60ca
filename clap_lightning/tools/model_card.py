"""The model card ``export`` writes as ``README.md`` beside the weights: what the policy is, what it was trained on
and how, and, given a results file, how it scored under which protocol."""

from __future__ import annotations

import json
import re
from pathlib import Path, PureWindowsPath

DIMENSIONS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")

# an absolute path: POSIX (not the path part of a URL), home-relative or Windows; quoted (may hold spaces) or bare
_ROOT = r"(?:/|~/|[A-Za-z]:[\\/])"
_QUOTED_PATH = re.compile(rf"""(?P<quote>['"])(?P<path>{_ROOT}[^'"\n]*)(?P=quote)""")
_BARE_PATH = re.compile(rf"""(?<![\w/.:~\\-])(?P<path>{_ROOT}[^\s'",\]\}}\)`]+)""")


def _name(path: str) -> str:
    """A local path's last part (its file or folder name): what a reader of the card can use of it."""
    name = PureWindowsPath(path).name if re.match(r"[A-Za-z]:", path) else Path(path.rstrip("/")).name
    return name or "."


def publishable(text: str) -> str:
    """``text`` with every absolute path (``/home/me/runs/x.ckpt``, ``~/data``, ``C:\\data``) replaced by its file
    name: a published card says what a run used, not where it lay on one machine."""
    text = _QUOTED_PATH.sub(lambda m: m["quote"] + _name(m["path"]) + m["quote"], text)
    return _BARE_PATH.sub(lambda m: _name(m["path"]), text)


def _fmt(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _args(init_args: dict) -> str:
    return (
        ", ".join(f"`{k}={publishable(_fmt(v))}`" for k, v in init_args.items() if v is not None)
        or "defaults"
    )


def _decoding(decoding: dict) -> str:
    """``Policy.decoding()`` in one line of the card."""
    return (
        f"{decoding['strategy']}, at most {decoding['max_new_tokens']} tokens; the model's generation_config is "
        f"{decoding['checkpoint_generation_config']}"
    )


def _training(checkpoint: dict) -> list[str]:
    if "global_step" not in checkpoint:
        return ["- the checkpoint carries no training counters (not written by Lightning's fit)"]
    lines = [f"- steps: {checkpoint['global_step']}, epochs: {checkpoint.get('epoch', -1) + 1}"]
    optimizers = checkpoint.get("optimizer_states") or []
    if optimizers:
        group = optimizers[0]["param_groups"][0]
        keys = [k for k in ("initial_lr", "max_lr", "weight_decay") if k in group]
        lines.append("- optimizer: " + ", ".join(f"{k} {_fmt(group[k])}" for k in keys))
    schedulers = checkpoint.get("lr_schedulers") or []
    if schedulers and "total_steps" in schedulers[0]:
        lines.append(f"- learning-rate schedule over {schedulers[0]['total_steps']} steps")
    lines.append(f"- Lightning {checkpoint.get('pytorch-lightning_version', '?')}")
    return lines


def _results(path: str) -> list[str]:
    data = json.loads(Path(path).read_text())
    lines = [
        f"Closed-loop results from `{Path(path).name}` ({'complete' if data.get('complete') else 'incomplete'} run):",
        "",
        "| suite | episodes | success | 95 % CI |",
        "|---|---|---|---|",
    ]
    for suite, row in data.get("suites", {}).items():
        low, high = row["ci95"]
        rate = row["success_rate"]
        lines.append(
            f"| {suite} | {row['episodes']} | {'-' if rate is None else f'{100 * rate:.1f} %'} | "
            f"[{100 * low:.1f}, {100 * high:.1f}] |"
        )
    fingerprint = data.get("fingerprint", {})
    protocol = fingerprint.get("protocol", {})
    if protocol:
        lines += ["", "Protocol fingerprint:", ""]
        lines += [f"- {k}: `{v}`" for k, v in protocol.items()]
        for key in ("step_limits", "renderer", "versions"):
            if key in fingerprint:
                lines.append(f"- {key}: `{fingerprint[key]}`")
    return lines


def model_card(
    policy,
    checkpoint: dict,
    source: str,
    name: str,
    results: str | None = None,
    training_config: str | None = None,
) -> str:
    """The card's Markdown. ``checkpoint`` is the loaded Lightning checkpoint (its training counters), ``name``
    the exported folder's, ``source`` the checkpoint file (the card names it, not its local path), ``results`` an
    ``evaluate`` results file, ``training_config`` the fit's ``config.yaml`` (quoted with every absolute path cut
    to its file name, as in the components' arguments: ``publishable``)."""
    from clap_lightning.plugins import spec
    from clap_lightning.spec import checkpoint_digest

    backbone, representation = spec(policy.backbone), spec(policy.representation)
    metadata = policy.metadata
    units = metadata.units
    lines = [
        "---",
        "library_name: transformers",
        "pipeline_tag: robotics",
        "tags: [clap_lightning, vision-language-action, robotics]",
        "---",
        "",
        f"# {name}: a vision-language-action policy trained with clap_lightning",
        "",
        "A vision-language model fine-tuned to *write* robot actions as text, with no architecture change. "
        "Load it with `clap_lightning.policy.Policy.from_pretrained(folder)` (or serve it with "
        "`python -m clap_lightning serve --checkpoint folder`); `AutoModelForImageTextToText.from_pretrained` "
        "loads the model alone, and `action_config.json` holds what acting needs beyond it.",
        "",
        "## Model",
        "",
        f"- backbone: `{backbone['class_path']}` ({_args(backbone.get('init_args', {}))})",
        f"- representation: `{representation['class_path']}` ({_args(representation.get('init_args', {}))})",
        f"- chunk: {policy.horizon} steps × {policy.representation.action_dim} dimensions, "
        f"{policy.representation.num_bins} bins per dimension",
        f"- inputs: two upright camera images tiled into {metadata.image.image_size} px "
        f"({metadata.image.tiling}), the instruction ({metadata.instruction or 'undeclared'} convention)"
        + (", and the robot state" if metadata.state_stats is not None else ""),
        f"- decoding: {_decoding(policy.decoding())}",
        "",
        "## Action statistics (the de-normalisation of the bins)",
        "",
        f"Units: {units.meters_per_unit} m and {units.radians_per_unit} rad per action unit; gripper "
        f"{units.gripper_open} is open.",
        "",
        "| dimension | min | max |",
        "|---|---|---|",
    ]
    names = (
        DIMENSIONS if metadata.stats.dim == len(DIMENSIONS) else [str(i) for i in range(metadata.stats.dim)]
    )
    for name, low, high in zip(names, metadata.stats.min, metadata.stats.max, strict=True):
        lines.append(f"| {name} | {low:.6g} | {high:.6g} |")
    if metadata.state_stats is not None:
        bins = f" on {metadata.state_bins} bins" if metadata.state_bins is not None else ""
        lines += [
            "",
            f"Robot state: {metadata.state_stats.dim} numbers, binned{bins} with their own min/max.",
        ]
    source_line = f"- source checkpoint: `{Path(source).name}` (digest `{checkpoint_digest(source)}`)"
    lines += ["", "## Training", "", *_training(checkpoint), source_line]
    if training_config is not None:
        lines += [
            "",
            "The fit's configuration (local paths cut to their file names):",
            "",
            "```yaml",
            publishable(Path(training_config).read_text().rstrip()),
            "```",
        ]
    lines += ["", "## Evaluation", ""]
    if results is not None:
        lines += _results(results)
    else:
        lines.append("No results file was given to `export` (`--results eval.json`).")
    return "\n".join(lines) + "\n"
