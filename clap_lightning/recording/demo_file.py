"""The LIBERO-format HDF5 file ``record`` writes for one task (the layout of LIBERO's ``create_dataset.py``), and
the recording config a file stores to be reused."""

from __future__ import annotations

import json
import os

import numpy as np


def cached_config(path: str) -> dict | None:
    """The ``recording`` config stored in a demo file; None when the file is missing or unreadable."""
    import h5py

    if not os.path.exists(path):
        return None
    try:
        with h5py.File(path, "r") as f:
            return json.loads(f["data"].attrs["recording"])
    except (OSError, KeyError, ValueError):
        return None


def task_attrs(env) -> dict:
    """What a file says of its task, read from a `LiberoEnv` (small: it travels from a worker with each demo)."""
    return {
        "problem_name": env.robosuite_env.parsed_problem["problem_name"],
        "domain_name": getattr(env.env, "domain_name", None),
        "bddl_file": env.bddl_file,
        "bddl_instruction": env.bddl_instruction,
        "env_kwargs": dict(env.env_kwargs),
    }


def write_demo_file(path: str, task: dict, demos: list[dict], config: dict) -> None:
    """Write the successful demos of one task atomically.

    Args:
        path: the file.
        task: `task_attrs` of the task's env.
        demos: per demo, in the file's order, ``{"init_state", "reset_index", "arrays"}`` (``record``'s arrays).
        config: the recording config (``DemoRecording.file_config``), stored as ``data.attrs["recording"]``.
    """
    import h5py

    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    env_args = {
        "type": 1,
        "env_name": task["problem_name"],
        "problem_name": task["problem_name"],
        "bddl_file": task["bddl_file"],
        "env_kwargs": {
            **task["env_kwargs"],
            "camera_names": ["agentview", "robot0_eye_in_hand"],
            "control_freq": 20,
        },
    }
    problem_info = {
        "problem_name": task["problem_name"],
        "domain_name": task["domain_name"],
        "language_instruction": task["bddl_instruction"],
    }
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = task["problem_name"]
        data.attrs["problem_info"] = json.dumps(problem_info)
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = task["bddl_file"]
        with open(task["bddl_file"]) as bddl:
            data.attrs["bddl_file_content"] = bddl.read()
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["recording"] = json.dumps(config)
        total = 0
        for i, recorded in enumerate(demos):
            arrays = recorded["arrays"]
            demo = data.create_group(f"demo_{i}")
            n = len(arrays["actions"])
            success_step = int(arrays["success_step"])  # only successful demos are written
            obs = demo.create_group("obs")
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                frames = arrays[key].astype(np.uint8)
                obs.create_dataset(
                    key, data=frames, chunks=(1, *frames.shape[1:]), compression="gzip", compression_opts=4
                )
            obs.create_dataset("gripper_states", data=arrays["gripper_states"])
            obs.create_dataset("joint_states", data=arrays["joint_states"])
            obs.create_dataset("ee_states", data=arrays["ee_states"])
            obs.create_dataset("ee_pos", data=arrays["ee_states"][:, :3])
            obs.create_dataset("ee_ori", data=arrays["ee_states"][:, 3:])
            demo.create_dataset("actions", data=arrays["actions"])
            demo.create_dataset("states", data=arrays["states"])
            demo.create_dataset("robot_states", data=arrays["robot_states"])
            # LIBERO's convention for successful demos: sparse reward (from the success step on; steps the
            # expert recorded after it keep it) and done on the last step only.
            rewards = np.zeros(n)
            rewards[success_step:] = 1.0
            dones = np.zeros(n, dtype=np.uint8)
            dones[-1] = 1
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=dones)
            demo.attrs["num_samples"] = n
            demo.attrs["success_step"] = success_step
            demo.attrs["init_state"] = recorded["init_state"]
            # Fixture placement depends on how many resets the env had seen: replaying needs the same count.
            demo.attrs["env_reset_index"] = recorded["reset_index"]
            total += n
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = total
    os.replace(tmp, path)
