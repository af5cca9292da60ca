"""A new simulation that rebuilds only what changes.

robosuite's hard reset (the protocol's default) destroys the simulation and builds it again from the scene's XML,
and LIBERO's XML is the same at every reset of a task. Each LIBERO scene loads three 4096² textures and hundreds
of thousands of mesh vertices, so the rebuild costs seconds on a CPU: compiling the XML, uploading the textures
to a new GL context. Here, per process:

- :func:`cached_compilation` makes robosuite's ``MjSim.from_xml_string`` compile each distinct XML once and give
  every new simulation its own copy of that model (``mj_copyModel``: the same model bit for bit);
- :func:`release_render_context` keeps a simulation's offscreen render context (GL context and uploaded assets)
  before robosuite destroys the simulation (a hard reset, an env closed), and the next simulation of the same
  scene built inside :func:`cached_compilation` gets it instead of a new one.

The new simulation's physics and frames are those of a fresh build: ``tests/sim/test_sim_protocol.py`` compares
them, bit for bit, with LIBERO's own sequential run, and ``benchmarks/bench_reset.py`` measures the saving.
The last :data:`KEEP` compiled scenes (≈ 260 MB each) and one render context are kept.
"""

from __future__ import annotations

import atexit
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
_contexts: dict[str, object] = {}  # scene digest -> a render context detached from its simulation (one kept)
_freed_at_exit = False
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


def _digest(xml: str) -> str:
    return hashlib.sha256(xml.encode()).hexdigest()


def clear() -> None:
    """Forget every compiled scene and free the kept render context of this process."""
    _models.clear()
    _contexts.clear()  # the last reference: MjRenderContext.__del__ frees its MjrContext and GL context


@contextlib.contextmanager
def cached_compilation() -> Iterator[None]:
    """While inside, robosuite's ``MjSim.from_xml_string`` compiles each distinct scene once per process, and a
    new simulation of the scene whose render context was released gets that context."""
    if not ENABLED:
        yield
        return
    from robosuite.utils import binding_utils

    sim_class = binding_utils.MjSim
    original = sim_class.__dict__["from_xml_string"]

    def from_xml_string(cls, xml):
        scene = _digest(xml)
        sim = cls(compiled_model(xml))
        setattr(sim, _SCENE, scene)
        context = _contexts.pop(scene, None)
        # another scene's: freed now, before robosuite makes this simulation's context (one GL context at a
        # time: a new one made while another lives renders black here)
        _contexts.clear()
        if context is not None:
            _attach(context, sim)
        return sim

    sim_class.from_xml_string = classmethod(from_xml_string)
    try:
        yield
    finally:
        sim_class.from_xml_string = original


def release_render_context(sim) -> None:
    """Detach ``sim``'s offscreen render context before robosuite destroys ``sim``, and keep it for the next
    simulation of the same scene (freeing the one kept for another scene first: freeing an EGL context releases
    the current one, so it must happen before, not after, a new context is made). Does nothing for a simulation
    built outside :func:`cached_compilation`."""
    context = getattr(sim, "_render_context_offscreen", None) if sim is not None else None
    scene = getattr(sim, _SCENE, None) if sim is not None else None
    if not ENABLED or context is None or scene is None:
        return
    sim._render_context_offscreen = None  # robosuite's destroy would free it with the simulation
    global _freed_at_exit
    if not _freed_at_exit:  # registered after robosuite's EGL display teardown, so it runs before it
        atexit.register(clear)
        _freed_at_exit = True
    _contexts.clear()
    _contexts[scene] = context


def _attach(context, sim) -> None:
    """What ``MjRenderContext.__init__`` does with a new simulation, minus the GL context and the MjrContext:
    those of the same compiled scene are kept."""
    import mujoco

    context.gl_ctx.make_current()
    sim.forward()
    sim.add_render_context(context)
    context.sim, context.model, context.data = sim, sim.model, sim.data
    context.scn = mujoco.MjvScene(sim.model._model, maxgeom=1000)
