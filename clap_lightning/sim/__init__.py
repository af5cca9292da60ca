"""LIBERO / LIBERO-PRO simulation: environments, the suite table, the protocol, the scripted expert, the episode loop,
its workers and the driver of closed-loop evaluation (recording the expert's demos is ``recording/``, the results
of an evaluation ``results/``).

Everything heavy (libero, robosuite, mujoco) is imported inside functions so the core imports anywhere.
"""
