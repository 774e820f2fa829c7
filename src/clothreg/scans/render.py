"""Headless depth rendering with pyrender (OSMesa on CPU machines, EGL on GPU nodes).

One :class:`DepthRenderer` per process: the OpenGL context and the cameras are made once,
each frame only swaps the mesh. pyrender picks its OpenGL platform when first imported,
so :func:`import_pyrender` sets ``PYOPENGL_PLATFORM`` before that.
"""

from __future__ import annotations

import importlib
import os
import sys
from types import ModuleType

import numpy as np

from clothreg.errors import ConfigError
from clothreg.scans.rig import CameraRig

BACKENDS = ("osmesa", "egl")


def import_pyrender(backend: str = "osmesa") -> ModuleType:
    """pyrender on the requested headless platform (refuses to mix platforms in a process)."""
    if backend not in BACKENDS:
        raise ConfigError(f"scans.backend: {backend!r} is not one of {BACKENDS}")
    current = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL" in sys.modules and current and current != backend:
        raise ConfigError(f"scans.backend={backend}, but this process already loaded OpenGL "
                          f"for PYOPENGL_PLATFORM={current}")
    os.environ["PYOPENGL_PLATFORM"] = backend
    try:
        return importlib.import_module("pyrender")
    except (ImportError, OSError, AttributeError) as exc:
        raise ConfigError(f"scans.backend={backend}: cannot import pyrender ({exc})") from exc


def stable_program_cache(pyrender: ModuleType) -> object:
    """A pyrender shader-program cache that actually hits.

    pyrender keys its cache by the current OpenGL context object; with PyOpenGL >= 3.1.7
    on OSMesa every lookup gets a new, unequal context pointer object, so every render
    compiled a new shader program and never freed it (about 0.5 MB and a few ms per
    view). One renderer has one context, so the context can be left out of the key.
    """
    from pyrender.shader_program import ShaderProgram, ShaderProgramCache

    class StableProgramCache(ShaderProgramCache):
        def __init__(self) -> None:
            super().__init__()
            self._by_shaders: dict[tuple, ShaderProgram] = {}

        def get_program(self, vertex_shader: str, fragment_shader: str,
                        geometry_shader: str | None = None,
                        defines: dict[str, int] | None = None) -> ShaderProgram:
            key = (vertex_shader, fragment_shader, geometry_shader,
                   tuple(sorted((defines or {}).items())))
            if key not in self._by_shaders:
                self._by_shaders[key] = super().get_program(
                    vertex_shader, fragment_shader, geometry_shader, defines)
            return self._by_shaders[key]

        def clear(self) -> None:
            super().clear()
            self._by_shaders = {}

    return StableProgramCache()


class DepthRenderer:
    """Z-depth images (mm along each camera's axis, 0 where nothing) of a mesh from a rig."""

    def __init__(self, rig: CameraRig, backend: str = "osmesa") -> None:
        self._pyrender = pyrender = import_pyrender(backend)
        self.rig = rig
        self._renderer = None
        try:
            self._renderer = pyrender.OffscreenRenderer(rig.width, rig.height)
        except Exception as exc:  # OpenGL's errors have no common base class
            raise ConfigError(f"scans.backend={backend}: cannot start headless OpenGL ({exc}); "
                              "OSMesa needs libosmesa6, EGL a GPU driver") from exc
        # The renderer inside the OffscreenRenderer owns the cache (no public handle).
        self._renderer._renderer._program_cache = stable_program_cache(pyrender)
        self._scene = pyrender.Scene(ambient_light=np.zeros(3))
        camera = pyrender.IntrinsicsCamera(rig.fx, rig.fy, rig.cx, rig.cy,
                                           znear=rig.znear, zfar=rig.zfar)
        self._cameras = [self._scene.add(camera, pose=pose) for pose in rig.poses_gl]
        # Cloth is a thin open surface: both sides must occlude (no back-face culling).
        self._material = pyrender.MetallicRoughnessMaterial(doubleSided=True)
        self._mesh_node = None

    def set_mesh(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        pyrender = self._pyrender
        if self._mesh_node is not None:
            self._scene.remove_node(self._mesh_node)
        primitive = pyrender.Primitive(positions=np.ascontiguousarray(vertices, np.float32),
                                       indices=np.ascontiguousarray(faces, np.uint32),
                                       material=self._material)
        self._mesh_node = self._scene.add(pyrender.Mesh([primitive]))

    def render(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """[C, H, W] float32 z-depth of the mesh seen by every camera of the rig."""
        self.set_mesh(vertices, faces)
        flags = self._pyrender.RenderFlags.DEPTH_ONLY
        depths = np.empty((self.rig.num_cameras, self.rig.height, self.rig.width), np.float32)
        for i, node in enumerate(self._cameras):
            self._scene.main_camera_node = node
            depths[i] = self._renderer.render(self._scene, flags=flags)
        return depths

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> DepthRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
