"""The results file of ``evaluate``: per-episode records and their summary, rewritten atomically after every
episode (so an interrupted run resumes), under the fingerprint of everything that makes two runs comparable."""

from __future__ import annotations

import json
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from clap_lightning.results.summary import summarize
from clap_lightning.sim.generated import same_generation
from clap_lightning.sim.protocol import RolloutProtocol
from clap_lightning.sim.rollout import EpisodeResult
from clap_lightning.unreadable import UnreadableFileError

RESULTS_VERSION = 1


def selection_of(keys: list[tuple[str, int, int]]) -> dict:
    """The selection a list of ``(suite, task_id, init state)`` keys makes: ``suites`` (in run order),
    ``task_ids`` per suite, the ``init_states`` and ``episodes_per_task`` (how many init states each task runs).

    Args:
        keys: the episodes (``protocol.episode_keys``: every task of a suite runs the same init states).
    """
    suites = list(dict.fromkeys(key[0] for key in keys))
    init_states = sorted({key[2] for key in keys})
    return {
        "suites": suites,
        "task_ids": {suite: sorted({k[1] for k in keys if k[0] == suite}) for suite in suites},
        "init_states": init_states,
        "episodes_per_task": len(init_states),
    }


def selected_keys(selection: dict) -> set[tuple[str, int, int]]:
    """Every ``(suite, task_id, init state)`` a fingerprint's ``selection`` (``selection_of``) names."""
    return {
        (suite, task_id, state)
        for suite in selection["suites"]
        for task_id in selection["task_ids"][suite]
        for state in selection["init_states"]
    }


def protocol_fingerprint(
    protocol: RolloutProtocol,
    renderer: str | None,
    keys: list[tuple[str, int, int]],
    generated: dict[str, dict] | None = None,
) -> dict:
    """Everything that must match for two results to be comparable (and for a file to be resumed).

    Args:
        protocol: the settled protocol; every field is recorded.
        renderer: the MuJoCo renderer (or the test env factory's name).
        keys: the episodes run; their ``selection`` (suites, task ids, init states, episodes per task) is
            recorded, and a file is resumed only by a selection that names every episode in it.
        generated: each generated LIBERO-PRO suite's spec (``GeneratedSuite.spec``), recorded whole; without one
            the protocol's ``perturbation_seed`` is left out (it changes nothing then).
    """
    from clap_lightning.sim.env import package_versions

    recorded = protocol.to_dict()
    if not generated:  # the seed of generated suites changes nothing else: files without them stay comparable
        recorded.pop("perturbation_seed")
    extra = {"generated": generated} if generated else {}
    selection = selection_of(keys)
    suites = selection["suites"]
    return extra | {
        "protocol": recorded,
        "selection": selection,
        "step_limits": {suite: protocol.step_limit(suite) for suite in suites},
        "versions": package_versions(),
        "renderer": renderer,
        "instruction": protocol.instruction,
        "frames": "upright: the env wrapper rotates LIBERO's raw frames by 180°, the policy never flips",
        "episode_placement": "episode i: init state i and the i-th reset of the seeded stream (sequential run)",
    }


def _policy(record: dict) -> str:
    """A results file's ``policy`` entry in a message: its kind, checkpoint and digest."""
    if record.get("kind") != "model":
        return f"--policy {record.get('kind')}"
    return f"checkpoint {record.get('checkpoint')}, digest {record.get('digest') or 'not recorded'}"


def _ranges(values: list[int]) -> str:
    """``[0, 1, 2, 5]`` → ``0..2, 5``: a selection in an error message."""
    runs: list[list[int]] = []
    for value in sorted(values):
        if runs and value == runs[-1][1] + 1:
            runs[-1][1] = value
        else:
            runs.append([value, value])
    return ", ".join(f"{a}..{b}" if b > a else f"{a}" for a, b in runs)


class ResultsFile:
    """The JSON results file, rewritten atomically after every episode so an interrupted run can resume.

    Args:
        path: the file.
        header: ``{"policy": ..., "fingerprint": ...}`` and, with generated suites, their per-task ``validity``
            (``validity.prepare_suites``); an existing file is resumed only under the same policy and fingerprint,
            by a selection (``fingerprint["selection"]``) that names every episode in it.
        overwrite: discard an existing file instead of resuming it.
    """

    def __init__(self, path: str | Path, header: dict, overwrite: bool = False):
        self.path = Path(path)
        self.header = header
        self.episodes: dict[tuple[str, int, int], dict] = {}
        if self.path.exists() and not overwrite:
            self._load()

    def _load(self) -> None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            remedy = "pass --overwrite true to start over, or use another --output"
            raise UnreadableFileError(self.path, "results file", error, remedy) from None
        if not isinstance(data, dict) or not isinstance(data.get("episodes", []), list):
            error = ValueError(f"a JSON {type(data).__name__} without an episode list")
            raise UnreadableFileError(self.path, "results file", error, "pass --overwrite true to start over")
        stored_fp, current_fp = data.get("fingerprint", {}), self.header["fingerprint"]
        stored_policy, current_policy = data.get("policy") or {}, self.header["policy"]
        if (
            current_policy.get("digest") is not None
            and stored_policy.get("digest") != current_policy["digest"]
        ):
            raise ValueError(
                f"{self.path} holds the results of another policy ({_policy(stored_policy)}) than --checkpoint "
                f"{current_policy['checkpoint']} (digest {current_policy['digest']}); pass --overwrite true to "
                "start over, or use another --output"
            )
        if current_policy.get("digest") is not None:  # a checkpoint is its digest, wherever it lies
            stored_policy = {**stored_policy, "checkpoint": current_policy["checkpoint"]}
        checks = {"policy": (stored_policy, current_policy)}
        for name in ("protocol", "versions", "renderer", "instruction", "frames", "episode_placement"):
            checks[name] = (stored_fp.get(name), current_fp.get(name))
        # suites may be added on resume; the limits (and generated suites' specs) of the suites in both must agree
        shared = set(stored_fp.get("step_limits", {})) & set(current_fp["step_limits"])
        checks["step_limits"] = tuple(
            {s: fp.get("step_limits", {})[s] for s in shared} for fp in (stored_fp, current_fp)
        )
        stored_specs, current_specs = (
            {s: spec for s, spec in (fp.get("generated") or {}).items() if s in shared}
            for fp in (stored_fp, current_fp)
        )
        if set(stored_specs) != set(current_specs) or not all(
            same_generation(stored_specs[s], current_specs[s]) for s in stored_specs
        ):  # more init states generated since is the same suite; other scenes are not
            checks["generated"] = (stored_specs, current_specs)
        for name, (stored, current) in checks.items():
            if stored != current:
                raise ValueError(
                    f"{self.path} was written with a different {name}: {stored!r} (file) vs {current!r} (now); "
                    "use another --output or pass --overwrite true"
                )
        episodes = data.get("episodes", [])
        self._check_selection(episodes, current_fp["selection"])
        for record in episodes:
            self.episodes[(record["suite"], record["task_id"], record["episode"])] = record

    def _check_selection(self, episodes: list[dict], selection: dict) -> None:
        """Refuse a file holding an episode this run's ``selection`` does not name: its summary would count it
        in this selection's (and call the file complete). The error names the file and the first key that
        differs: ``suites``, ``task_ids`` of a suite, then ``init_states``."""
        keys = selected_keys(selection)
        outside = [r for r in episodes if (r["suite"], r["task_id"], r["episode"]) not in keys]
        if not outside:
            return
        suites = sorted({r["suite"] for r in outside} - set(selection["suites"]))
        if suites:
            held = f"suites {suites}"
            selected = f"--suites {selection['suites']}"
        else:
            tasks = {
                suite: sorted({r["task_id"] for r in outside if r["suite"] == suite} - set(chosen))
                for suite, chosen in selection["task_ids"].items()
            }
            suite = next((suite for suite, ids in tasks.items() if ids), None)
            if suite is not None:
                held = f"task ids {tasks[suite]} of {suite}"
                selected = f"--task_ids {selection['task_ids'][suite]}"
            else:
                held = f"init states {sorted({r['episode'] for r in outside})}"
                selected = f"init states {_ranges(selection['init_states'])}"
        raise ValueError(
            f"{self.path} holds episodes from {held} that this run does not select ({selected}); its summary "
            "would count them in this selection's: select them too, use another --output or pass --overwrite true"
        )

    def add(self, result: EpisodeResult) -> None:
        self.episodes[result.key] = result.record()
        self.write()

    def write(self, complete: bool = False) -> dict:
        episodes = [self.episodes[k] for k in sorted(self.episodes)]
        data = {
            "version": RESULTS_VERSION,
            **self.header,
            "updated": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "complete": complete,
            **summarize(episodes, self.header.get("validity")),
            "episodes": episodes,
        }
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as handle:
            json.dump(data, handle, indent=1)
        os.replace(tmp, self.path)
        return data
