"""Pick a headless OpenGL backend for MuJoCo rendering: EGL first, then OSMesa.

MuJoCo reads `MUJOCO_GL` once, at import, so the probe runs in a child process and
the choice is exported before anything imports mujoco in this process.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

CANDIDATES = ("egl", "osmesa")

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
r = mujoco.Renderer(m, 16, 16)
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r.update_scene(d)
img = r.render()
assert img.shape == (16, 16, 3)
print("ok")
"""


def backend_env(backend: str) -> dict[str, str]:
    """Environment variables that make MuJoCo and PyOpenGL use `backend`."""
    return {"MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}


def probe_backend(backend: str, timeout: float = 60.0) -> tuple[bool, str]:
    """Render a 16×16 frame in a child process with `backend`; return (works, detail)."""
    env = {**os.environ, **backend_env(backend)}
    try:
        proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, f"timed out after {timeout:.0f}s"
    if proc.returncode == 0 and "ok" in proc.stdout:
        return True, "renders"
    tail = (proc.stderr.strip().splitlines() or ["unknown error"])[-1]
    return False, tail


@functools.cache
def working_backend() -> str | None:
    """The first headless backend that renders here, or None."""
    for backend in CANDIDATES:
        ok, _ = probe_backend(backend)
        if ok:
            return backend
    return None


def ensure_headless_gl() -> str | None:
    """Export a working `MUJOCO_GL` unless the user already chose one; return the backend."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen if chosen != "glfw" else "")
        return chosen
    backend = working_backend()
    if backend is not None:
        os.environ.update(backend_env(backend))
    return backend
