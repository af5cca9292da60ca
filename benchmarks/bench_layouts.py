"""A benchmark where looking is required: one LIBERO task in two layouts under one instruction.

LIBERO-PRO's ``<suite>_swap`` layout of a task puts its objects elsewhere and keeps the instruction, so a policy
that does not look at the scene cannot tell the two layouts apart. The scripted expert records demos of the task
in both layouts (the first N init states of ``--train`` in each); the small tiny Qwen3.5 is trained from scratch
on both with the learning benchmark's recipe (``configs/quickstart.yaml`` +
``configs/examples/learning_benchmark.yaml``, the data from both layouts' files) into a fresh run folder; each
checkpoint is evaluated on the ``--validation`` init states of both layouts, the best one once on the
``--test`` init states of both. Beside it, every blind baseline that does not see the layout, on the same test
episodes: the mean of all demos replayed on both layouts, and each layout's mean replayed on both. Before any
of it, the script checks that the instructions are equal and that the scripted expert solves both layouts from
every validation and test init state (the recorder already fails on a training init state it cannot solve)::

    python benchmarks/bench_layouts.py --suite libero_spatial --task_id 0 --demos 20 --steps '[3000, 6000]' \
      --train 10:30 --validation 0:10 --test 30:50 --ensemble 0.5

``--baselines_only true`` stops after the checks, the recordings and the blind baselines (no model: minutes);
``--resume <run folder>`` continues an interrupted call from its checkpoints and partial results files.
Success per layout and over both, with 95 % Wilson intervals, printed and written to ``results.json``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from benchmarks.bench_learning import choose, fit, fraction, fresh_folder, rate, splits


def bench_layouts(
    suite: str = "libero_spatial",
    task_id: int = 0,
    demos: int = 20,
    steps: list[int] = [6000],  # noqa: B006 - shown by --help; never mutated
    train: list[int] | str = "10:30",
    validation: list[int] | str = "0:10",
    test: list[int] | str = "30:50",
    output: str = "runs/bench_layouts",
    camera_size: int = 128,
    replay_bins: int = 1000,
    num_workers: int = 2,
    ensemble: float | None = 0.5,
    max_steps: int | None = None,
    baselines_only: bool = False,
    videos: bool = True,
    recipe: list[str] = [],  # noqa: B006
    test_run: bool = True,
    resume: str | None = None,
) -> dict:
    """Train one policy on one task's demos in its base and ``_swap`` layouts; report it beside the layout-blind
    baselines on both layouts' test init states.

    Args:
        suite: the base suite (libero_spatial, libero_object, libero_goal or libero_10); the other layout is
            ``<suite>_swap``.
        task_id: the task, the same in both suites (their instructions must be equal).
        demos: demos per layout (the first N init states of ``train``).
        steps: training steps at which a checkpoint is saved and validated (the run trains to the largest);
            with one, validation chooses nothing: the test runs first and validation last.
        train: the training init states of each layout, a range ``start:stop`` or a list.
        validation: the init states (of each layout) that choose the checkpoint.
        test: the init states (of each layout) the chosen checkpoint and the blind baselines are reported on.
        output: folder of the demos, the expert check, the blind replays (shared by the calls on the same demos),
            the runs (a fresh one per call) and ``results.json``.
        camera_size: camera resolution of the recordings and the rollouts (the expert's and the replays' actions
            do not depend on it: ``--baselines_only`` may record smaller).
        replay_bins: ``record``'s binned replays (each layout's demos on the grid of its own recording); 0 stores
            the expert's own actions.
        num_workers: simulator processes of the recording and of the evaluation.
        ensemble: the policy's temporal ensembling (``RolloutProtocol.ensemble``); None executes whole chunks.
            The blind replays execute their actions as they are.
        max_steps: the rollouts' step limit (None: the suite's); a smaller one only for a quick check.
        baselines_only: stop after the checks, the recordings and the blind baselines (no training).
        recipe: ``fit`` arguments layered on the benchmark's recipe, e.g.
            ``'["--model.representation=clap_lightning.representations.Vla0Representation"]'`` or
            ``'["--data.batch_size=8"]'``; stored in ``results.json`` (a try is named by what it changed).
        test_run: false for a validation try: every checkpoint (even a single one) is validated beside the blind
            baselines on the validation init states, and the test range is left untouched; the final choice's
            test is the same call with ``--test_run true --resume <run folder>`` (validation resumes from its
            files).
        videos: write one captioned mp4 per test episode of the chosen checkpoint (``<run>/test_videos/``).
            Ensembled, every step is rendered anyway; executing whole chunks, it renders the steps between.
        resume: an interrupted call's run folder (printed as ``run`` and named ``run_<demos>-<date>-<time>``):
            training is skipped when every ``--steps`` checkpoint is there, and each evaluation resumes its
            results file (the same arguments as that call: the files' fingerprints are checked).

    Returns:
        What ``results.json`` holds: the expert check, the baselines and (unless ``baselines_only``) the
        checkpoints' validation and the chosen one's test success, per layout and over both.
    """
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.recording.config import DemoRecording
    from clap_lightning.recording.demo_file import cached_config
    from clap_lightning.recording.record import record_demos
    from clap_lightning.results.summary import summarize
    from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol
    from clap_lightning.sim.suites import Suite

    swap = f"{suite}_swap"
    if Suite.of(suite).perturbation is not None or Suite.of(swap).perturbation != "swap":
        raise ValueError(f"--suite {suite!r} must be a base suite with a LIBERO-PRO _swap layout")
    layouts = [suite, swap]
    split = splits({"train": train, "validation": validation, "test": test}, layouts, task_id)
    if not 1 <= demos <= len(split["train"]):
        raise ValueError(f"--demos {demos} must be 1 .. {len(split['train'])} (the --train range {train!r})")
    if not steps or min(steps) < 1:
        raise ValueError(f"--steps {steps} needs at least one positive step count")
    if resume is not None and not (Path(resume) / "checkpoints").is_dir():
        raise FileNotFoundError(
            f"--resume {resume!r} is not a run folder of this benchmark (no checkpoints/)"
        )
    if resume is not None and (Path(resume) / "results.json").is_file():
        trained_recipe = json.loads((Path(resume) / "results.json").read_text()).get("recipe", [])
        if trained_recipe != list(recipe):
            raise ValueError(
                f"--recipe {list(recipe)} is not the recipe {trained_recipe} the run {resume} trained"
            )
    instruction = _one_instruction(layouts, task_id)
    out = Path(output)
    policy_protocol = RolloutProtocol(camera_size=camera_size, ensemble=ensemble, max_steps=max_steps)
    blind_protocol = RolloutProtocol(camera_size=camera_size, max_steps=max_steps)

    def episodes(init_states: list[int], protocol: RolloutProtocol) -> dict:
        return {
            "selection": EpisodeSelection(layouts, [task_id], init_states=init_states),
            "num_workers": num_workers,
            "protocol": protocol,
            "progress": False,
        }

    # the expert must solve every episode the benchmark reports, in both layouts (physics only: no frames), under
    # the suite's step limit whatever --max_steps says; its file keeps every init state it ever ran (the slowest
    # check: resumed, and extended by a later call's other ranges)
    checked = split["validation"] + split["test"]
    expert_file = out / "expert" / f"{suite}_task{task_id}_camera{camera_size}.json"
    earlier = (
        [e["episode"] for e in json.loads(expert_file.read_text())["episodes"]]
        if expert_file.is_file()
        else []
    )
    expert = evaluate(
        policy="expert", output=str(expert_file),
        **episodes(sorted(set(checked) | set(earlier)), RolloutProtocol(camera_size=camera_size)),
    )  # fmt: skip
    ran = [e for e in expert["episodes"] if e["episode"] in checked]
    unsolved = sorted({(e["suite"], e["episode"]) for e in ran if not e["success"]})
    if unsolved:
        failed = {episode for _, episode in unsolved}
        raise RuntimeError(
            f"the scripted expert fails task {task_id} from (layout, init state) {unsolved} of the validation "
            f"and test init states; pick init states it solves in both layouts (of these: "
            f"validation {[i for i in split['validation'] if i not in failed]}, test "
            f"{[i for i in split['test'] if i not in failed]}) or another task (its results: {expert_file})"
        )
    expert = summarize(ran)
    roots, recorded = {}, []
    for layout in layouts:
        roots[layout] = out / f"demos_{demos}" / layout
        recorded += record_demos(str(roots[layout]), DemoRecording(
            layout, [task_id], split["train"][:demos], camera_size=camera_size, replay_bins=replay_bins,
            num_workers=num_workers,
        ))  # fmt: skip
    files = [str(roots[layout] / layout) for layout in layouts]
    read = {e.instruction for e in LiberoHdf5Source(files).episodes()}
    if read != {instruction}:  # the all-demos mean and the training data need one instruction
        raise RuntimeError(f"the demo files {files} read as instructions {sorted(read)}, not {instruction!r}")
    run = fresh_folder(out, f"run_{demos}") if resume is None else Path(resume)
    blind = (
        ("mean of all demos", files),
        *((f"mean of {layout}'s demos", [f]) for layout, f in zip(layouts, files, strict=True)),
    )

    def blind_replays(phase: str) -> dict:
        """Every layout-blind replay on the ``phase`` init states of both layouts; their results files are
        shared by every call on the same demos (the recording configs their files store: demos recorded again
        from other init states are other demos), init states and protocol (a later try reads them)."""
        states = split[phase]
        key = blind_key(states, camera_size, max_steps, [cached_config(f) for f in recorded])
        baselines = {}
        for name, blind_files in blind:
            output = out / f"demos_{demos}" / "blind" / f"replay_{len(baselines)}_{phase}_{key}.json"
            data = evaluate(
                policy="replay", demos=blind_files, output=str(output), **episodes(states, blind_protocol)
            )
            baselines[name] = _per_layout(data, layouts)
        return baselines

    report = {
        "suite": suite,
        "task_id": task_id,
        "instruction": instruction,
        "demos_per_layout": demos,
        "train_init_states": split["train"][:demos],
        "validation_init_states": split["validation"],
        "test_init_states": split["test"],
        "run": str(run),
        "expert": _per_layout(expert, layouts),
        "blind_replays_test": blind_replays("test") if test_run else None,
        "blind_replays_validation": None if baselines_only else blind_replays("validation"),
        "recipe": list(recipe),
        "ensemble": ensemble,
        "max_steps": max_steps,
    }
    if not baselines_only:
        data_args = [
            "--data.source=clap_lightning.data.LiberoHdf5Source",
            f"--data.source.init_args.files={json.dumps(files)}",
        ]
        trained = run / "training.json"
        saved = [run / "checkpoints" / f"step={s}.ckpt" for s in steps]
        if resume is not None and all(c.is_file() for c in saved):
            # the interrupted call's training (its seconds, when it got to write them)
            train_s = json.loads(trained.read_text())["seconds"] if trained.is_file() else None
        else:
            last = run / "checkpoints" / "last.ckpt"
            start = _global_step(last) if last.is_file() else 0  # a resumed training's first step
            _save(report, run, out)  # the recipe, before hours of training
            train_s, _ = fit(run, steps, data_args, list(recipe))
            if start:  # this call trained steps start..max(steps) only: the whole run's time at its rate
                train_s *= max(steps) / (max(steps) - start)
            trained.write_text(json.dumps({"seconds": train_s, "steps": steps, "resumed_from_step": start}))
        report["train_minutes"] = None if train_s is None else round(train_s / 60, 1)
        fitted = run / "fit_metrics.json"
        report["train_end"] = json.loads(fitted.read_text()) if fitted.is_file() else None

        def validated(s: int) -> dict:
            checkpoint = run / "checkpoints" / f"step={s}.ckpt"
            data = evaluate(
                checkpoint=str(checkpoint), output=str(run / f"validation_step{s}.json"),
                **episodes(split["validation"], policy_protocol),
            )  # fmt: skip
            per_layout = _per_layout(data, layouts)
            return {
                "steps": s,
                "checkpoint": str(checkpoint),
                "validation": per_layout["both"],
                "per_layout": per_layout,
            }

        if len(steps) > 1 or not test_run:
            rows = [validated(s) for s in sorted(steps)]
            chosen = choose(rows)["steps"]
        else:  # one checkpoint: validation chooses nothing, so the test runs first and validation last
            rows, chosen = [], steps[0]
        report |= {"checkpoints": rows, "chosen_steps": chosen}
        if not test_run:
            _print(report, layouts)
            _save(report, run, out)
            return report
        chosen_checkpoint = str(run / "checkpoints" / f"step={chosen}.ckpt")
        tested = evaluate(
            checkpoint=chosen_checkpoint,
            output=str(run / "test.json"),
            record_video=videos,
            **episodes(split["test"], policy_protocol),
        )
        report["test"] = _per_layout(tested, layouts)
        _save(report, run, out)
        # the expert's demos from the test init states of both layouts (its own actions: the gap compares
        # losses on the same targets), read by the chosen checkpoint through `validate`
        test_files = []
        for layout in layouts:
            root = out / "test_demos" / layout
            record_demos(str(root), DemoRecording(
                layout, [task_id], split["test"], camera_size=camera_size, num_workers=num_workers,
            ), progress=False)  # fmt: skip
            test_files.append(str(root / layout))
        report["test_demos_validation"] = vision_gap(chosen_checkpoint, files, test_files, run)
        if not rows:
            _save(report, run, out)
            report["checkpoints"] = [validated(chosen)]
    _print(report, layouts)
    _save(report, run, out)
    return report


def _save(report: dict, run: Path, out: Path) -> None:
    """``results.json`` in the run folder and beside it (written after each evaluation that ends a phase)."""
    for folder in (run, out):
        (folder / "results.json").write_text(json.dumps(report, indent=2))


def vision_gap(checkpoint: str, train_files: list[str], demo_files: list[str], run: Path) -> dict:
    """``validate`` of ``checkpoint`` on the demos in ``demo_files`` (batches that mix their episodes and
    layouts): teacher-forced loss and action-token accuracy, ``val/vision_gap`` (the loss with each row given
    another row's different picture, minus the true loss: ≈ 0 for a model that ignores its images) and the
    decoded chunks' L1 on the first batch. Targets outside the checkpoint's action range are clipped to it."""
    from benchmarks.bench_learning import CONFIGS, project_cli

    args = ["validate", *(a for c in CONFIGS for a in ("--config", str(c)))]
    args += [
        "--data.source=clap_lightning.data.LiberoHdf5Source",
        f"--data.source.init_args.files={json.dumps(train_files)}",
        "--data.val_source=clap_lightning.data.LiberoHdf5Source",
        f"--data.val_source.init_args.files={json.dumps(demo_files)}",
        "--data.val_max_samples=256",
        "--trainer.limit_val_batches=1.0",
        "--trainer.enable_progress_bar=false",
        "--trainer.logger=false",
        "--trainer.callbacks=[]",
        f"--trainer.default_root_dir={run / 'test_demos_validation'}",
        f"--ckpt_path={checkpoint}",
    ]
    cli = project_cli(args)
    metrics = {k.removeprefix("val/"): round(float(v), 4) for k, v in cli.trainer.callback_metrics.items()}
    return {"files": demo_files, **metrics}


def _global_step(checkpoint: Path) -> int:
    import torch

    return int(torch.load(checkpoint, map_location="cpu", weights_only=False)["global_step"])


def _one_instruction(layouts: list[str], task_id: int) -> str:
    """The task's instruction, the same in every layout (else a blind policy could read the layout)."""
    from clap_lightning.sim.env import libero_benchmark

    texts = {layout: libero_benchmark(layout).get_task(task_id).language for layout in layouts}
    if len(set(texts.values())) != 1:
        raise ValueError(f"task {task_id} has different instructions in the two layouts: {texts}")
    return next(iter(texts.values()))


def _per_layout(results: dict, layouts: list[str]) -> dict:
    """Success in each layout and over both (an ``evaluate`` results file)."""
    return {layout: rate(results, layout) for layout in layouts} | {"both": rate(results)}


def blind_key(
    states: list[int], camera_size: int, max_steps: int | None, recordings: list[dict | None]
) -> str:
    """The name a blind replay's results file carries: what its episodes depend on (the init states, the
    protocol's camera size and step limit, and the recording config stored in each demo file)."""
    identity = [states, camera_size, max_steps, recordings]
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:10]


def _print(report: dict, layouts: list[str]) -> None:
    columns = [*layouts, "both"]
    print(
        f"\n{report['suite']} task {report['task_id']} ({report['instruction']!r}) in two layouts; "
        f"{report['demos_per_layout']} demos per layout (init states {report['train_init_states']}), "
        f"validation {report['validation_init_states']}, test {report['test_init_states']}"
    )
    print(f"{'':52}" + "".join(f"{c:>24}" for c in columns))

    def line(name: str, per_layout: dict) -> None:
        print(f"{name:52}" + "".join(f"{fraction(per_layout[c]):>24}" for c in columns))

    line("scripted expert (validation + test)", report["expert"])
    for phase in ("validation", "test"):
        for name, per_layout in (report.get(f"blind_replays_{phase}") or {}).items():
            line(f"{phase}, blind: {name}", per_layout)
    if report.get("recipe"):
        print(f"recipe: the benchmark's plus {' '.join(report['recipe'])}")
    rows = report.get("checkpoints", [])
    for row in rows:
        mark = " <- chosen" if len(rows) > 1 and row["steps"] == report["chosen_steps"] else ""
        line(f"validation, step {row['steps']}{mark}", row["per_layout"])
    if "test" in report:
        line(f"test, step {report['chosen_steps']}", report["test"])
    gap = report.get("test_demos_validation")
    if gap is not None:
        print(
            f"the chosen checkpoint on the expert's demos from the test init states (both layouts): "
            f"loss {gap.get('loss')}, action-token accuracy {gap.get('action_token_acc')}, "
            f"vision gap {gap.get('vision_gap')}"
        )
    print(flush=True)


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_layouts, as_positional=False)
