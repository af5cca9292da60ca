"""LIBERO / LIBERO-PRO simulation: environments, the suite table, the protocol, the scripted expert, the episode loop,
its workers and closed-loop evaluation (recording the expert's demos is ``recording/``).

Everything heavy (libero, robosuite, mujoco) is imported inside functions so the core imports anywhere.
"""
