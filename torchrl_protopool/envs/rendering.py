"""Rendering gymnasium envs where the report and frame collection need frames: MuJoCo on a
machine without a display, and pixel envs that keep the state observation.

MuJoCo draws through OpenGL. Without a display and without ``MUJOCO_GL``, gymnasium tries
GLFW, which cannot open a window, and MuJoCo then fails deep inside with ``mujoco.FatalError:
an OpenGL platform library has not been loaded``. :func:`prepare_rendering` chooses EGL
(offscreen, no display needed) before the env is built, or says in one line what to set.
"""

from __future__ import annotations

import ctypes.util
import os

import gymnasium as gym

from torchrl_protopool.errors import ProtopoolError

__all__ = ["RenderingError", "headless_mujoco_gl", "is_mujoco", "opengl_failure", "prepare_rendering"]

#: the variable MuJoCo and gymnasium read to pick the OpenGL backend (glfw, egl, osmesa)
MUJOCO_GL = "MUJOCO_GL"


class RenderingError(ProtopoolError, RuntimeError):
    """An env that cannot render on this machine; the message names the setting that fixes it."""


def is_mujoco(name: str) -> bool:
    """Whether the gymnasium id ``name`` is a MuJoCo env (its entry point lies in a MuJoCo
    module). Reads the registry only: MuJoCo itself is not imported."""
    try:
        spec = gym.spec(name)
    except gym.error.Error:
        return False
    return "mujoco" in str(spec.entry_point).lower()


def headless_mujoco_gl(name: str) -> str | None:
    """Set ``MUJOCO_GL=egl`` when the machine has no display, ``MUJOCO_GL`` is unset and libEGL
    is installed; returns the backend it set (``None``: the user's choice or a display stands).

    Gymnasium reads the variable when the env first renders, so this works even after MuJoCo
    was imported. Without libEGL there is nothing to choose: a one-line error says what to set.
    """
    if os.environ.get(MUJOCO_GL) or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    if ctypes.util.find_library("EGL") is None:
        raise RenderingError(
            f"{name} renders with OpenGL and this machine has no display nor libEGL: install libEGL "
            f"(apt-get install libegl1) and set {MUJOCO_GL}=egl, or set {MUJOCO_GL}=osmesa with libOSMesa."
        )
    os.environ[MUJOCO_GL] = "egl"
    return "egl"


def prepare_rendering(name: str, kwargs: dict) -> dict:
    """The :class:`~torchrl.envs.GymEnv` arguments for ``name``: with ``from_pixels=True``,
    ``pixels_only=False`` unless given (a policy acts on the state while frames are drawn), and
    MuJoCo's headless backend chosen (:func:`headless_mujoco_gl`)."""
    if not kwargs.get("from_pixels"):
        return kwargs
    if is_mujoco(name):
        headless_mujoco_gl(name)
    return {"pixels_only": False, **kwargs}


def opengl_failure(name: str, err: Exception) -> RenderingError | None:
    """The one-line error for MuJoCo's failure to get an OpenGL context, ``None`` for another error."""
    if type(err).__module__.split(".")[0] != "mujoco" or "OpenGL" not in str(err):
        return None
    chosen = os.environ.get(MUJOCO_GL)
    return RenderingError(
        f"{name} could not open an OpenGL context ({MUJOCO_GL}={chosen!r}): set {MUJOCO_GL}=egl "
        f"(offscreen, needs libEGL) or {MUJOCO_GL}=osmesa before building the env."
    )
