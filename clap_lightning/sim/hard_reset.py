"""A hard reset that rebuilds only what changes.

robosuite's hard reset (the protocol's default) destroys the simulation and builds it again from the scene's XML,
and LIBERO's XML is the same at every reset of a task. Each LIBERO scene loads three 4096² textures and hundreds
of thousands of mesh vertices, so the rebuild costs seconds on a CPU: compiling the XML, uploading the textures
to a new GL context. Here

- :func:`cached_compilation` makes robosuite's ``MjSim.from_xml_string`` compile each distinct XML once per
  process and give every new simulation its own copy of that model (``mj_copyModel``: the same model bit for bit);
- :func:`keep_render_context` carries the offscreen render context (GL context and uploaded assets) over a hard
  reset to the new simulation when its model is a copy of the same compiled scene.

The new simulation's physics and frames are those of a fresh build: ``tests/test_sim_protocol.py`` compares
them, bit for bit, with LIBERO's own sequential run, and ``benchmarks/bench_reset.py`` measures the saving.
The last :data:`KEEP` compiled scenes are kept per process (≈ 260 MB each).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
from collections import OrderedDict
from collections.abc import Iterator

KEEP = 2
"""Compiled scenes kept per process (an env's current scene and the previous one)."""
ENABLED = True
"""False: robosuite's own hard reset, everything rebuilt (``benchmarks/bench_reset.py`` compares the two)."""

_models: OrderedDict[str, object] = OrderedDict()
_SCENE = "_clap_scene"  # the digest of its XML, set on each simulation built inside cached_compilation


def compiled_model(xml: str):
    """A fresh ``mujoco.MjModel`` of ``xml``: a copy of the one compiled the first time this process saw it."""
    key = _digest(xml)
    model = _models.get(key)
    if model is None:
        model = _compile(xml)
        _models[key] = model
        while len(_models) > KEEP:
            _models.popitem(last=False)
    else:
        _models.move_to_end(key)
    return copy.copy(model)  # the kept one is never handed out: robosuite and LIBERO change theirs in place


def _compile(xml: str):
    import mujoco

    return mujoco.MjModel.from_xml_string(xml)


def clear() -> None:
    """Forget every compiled scene of this process."""
    _models.clear()


def _digest(xml: str) -> str:
    return hashlib.sha256(xml.encode()).hexdigest()


@contextlib.contextmanager
def cached_compilation() -> Iterator[None]:
    """While inside, robosuite's ``MjSim.from_xml_string`` compiles each distinct scene once per process."""
    if not ENABLED:
        yield
        return
    from robosuite.utils import binding_utils

    sim_class = binding_utils.MjSim
    original = sim_class.__dict__["from_xml_string"]

    def from_xml_string(cls, xml):
        sim = cls(compiled_model(xml))
        setattr(sim, _SCENE, _digest(xml))
        return sim

    sim_class.from_xml_string = classmethod(from_xml_string)
    try:
        yield
    finally:
        sim_class.from_xml_string = original


@contextlib.contextmanager
def keep_render_context(robosuite_env) -> Iterator[None]:
    """Around one ``reset()`` of ``robosuite_env``: a hard reset that builds the same compiled scene again gets the
    previous simulation's offscreen render context instead of a new one (no GL context, no texture upload).

    Only inside :func:`cached_compilation` are scenes known to be the same; another scene, or a fast reset, leaves
    robosuite's own behaviour: the old context is freed before the new one is made (freeing an EGL context
    releases the current one, so a late free would leave the new context's frames undefined).
    """
    if not (
        ENABLED and robosuite_env.hard_reset and _context(robosuite_env.sim) and _scene(robosuite_env.sim)
    ):
        yield
        return
    import mujoco

    scene = _scene(robosuite_env.sim)
    kept = [_context(robosuite_env.sim)]
    robosuite_env.sim._render_context_offscreen = None  # robosuite's destroy would free it with the old sim
    initialize = robosuite_env._initialize_sim

    def initialize_sim(*args, **kwargs):
        initialize(*args, **kwargs)
        context, sim = kept.pop(), robosuite_env.sim
        if _scene(sim) != scene:
            del context  # freed here, before robosuite makes the new scene's context
            return
        # what MjRenderContext.__init__ does with a new simulation, minus the GL context and MjrContext
        context.gl_ctx.make_current()
        sim.forward()
        sim.add_render_context(context)
        context.sim, context.model, context.data = sim, sim.model, sim.data
        context.scn = mujoco.MjvScene(sim.model._model, maxgeom=1000)

    robosuite_env._initialize_sim = initialize_sim
    try:
        yield
    finally:
        del robosuite_env._initialize_sim  # the class's method again
        kept.clear()  # a reset that failed before building its simulation: freed as robosuite would have


def _context(sim):
    return getattr(sim, "_render_context_offscreen", None) if sim is not None else None


def _scene(sim) -> str | None:
    return getattr(sim, _SCENE, None) if sim is not None else None
