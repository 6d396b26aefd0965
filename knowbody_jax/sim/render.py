"""CPU offscreen rendering of RGB and depth for the scene's cameras.

``mujoco.Renderer`` on EGL (or OSMesa; chosen in ``knowbody_jax._gl``).
Depth is metric optical depth Z along the camera's viewing axis (m).
Intrinsics follow MuJoCo's pinhole: ``fovy`` is the vertical field of view,
square pixels, principal point at the image centre, pixel centre = index+0.5.

``Renderer`` keeps, per camera and image kind, the last image and the scene
(``mujoco.MjvScene``: geoms, lights, GL cameras, flags) it was rendered
from: when ``update_scene`` gives the same scene again (nothing moved since:
e.g. the reviewer's observation and the next round's, taken on the same
simulator state), the image is returned again instead of rendered again.
``mjr_render`` is a pure function of the scene and the (static) render
context, so the pixels are the ones a new render gives (bit-identical).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from knowbody_jax._host import project_pinhole

_MJ_TO_CV = np.array([1.0, -1.0, -1.0])  # MuJoCo camera axes (y up, z backward) -> OpenCV (y down, z forward)

CAMERAS = ("wrist", "left", "right")


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_model(cls, model, camera: str, width: int, height: int) -> "Intrinsics":
        import mujoco

        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise KeyError(f"camera {camera!r} not in model")
        fovy = np.deg2rad(model.cam_fovy[cid])
        f = 0.5 * height / np.tan(0.5 * fovy)
        return cls(fx=f, fy=f, cx=0.5 * width, cy=0.5 * height, width=width, height=height)

    def as_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


class Renderer:
    """RGB + depth for named cameras. Use as a context manager or ``close()``."""

    def __init__(self, model, width: int = 320, height: int = 180):
        import mujoco

        self.model = model
        self.width, self.height = width, height
        try:
            self._rgb = mujoco.Renderer(model, height=height, width=width)
            self._depth = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # no GL context could be made
            raise RuntimeError(
                "offscreen rendering is unavailable: install Debian libegl1 + libgl1-mesa-dri "
                "(EGL) or libosmesa6 (OSMesa), or set MUJOCO_GL; " + str(exc)
            ) from exc
        self._depth.enable_depth_rendering()
        self._last: dict[tuple[str, str], tuple[tuple, np.ndarray]] = {}  # (kind, camera) -> (scene, image)
        #: renders skipped (the scene was the one of the last image of that camera and kind)
        self.reused = 0

    def rgb(self, data, camera: str, decorate=None) -> np.ndarray:
        """(H, W, 3) uint8 RGB. ``decorate(scene)``: called after
        ``update_scene`` and before rendering (e.g. to add geoms)."""
        self._rgb.update_scene(data, camera=camera)
        if decorate is not None:
            decorate(self._rgb.scene)
        return self._render(self._rgb, "rgb", camera)

    def depth(self, data, camera: str) -> np.ndarray:
        """(H, W) float32 metric depth Z (m)."""
        self._depth.update_scene(data, camera=camera)
        return self._render(self._depth, "depth", camera)

    def _render(self, r, kind: str, camera: str) -> np.ndarray:
        """Render ``r``'s scene, or return a copy of the last image of
        (``kind``, ``camera``) when its scene is the same (module docstring)."""
        scene = scene_state(r.scene)
        if scene is not None:  # the depth's metric conversion reads these model values
            m = self.model
            scene += (float(m.stat.extent), float(m.vis.map.znear), float(m.vis.map.zfar))
        last = self._last.get((kind, camera))
        if scene is not None and last is not None and last[0] == scene:
            self.reused += 1
            return last[1].copy()
        img = r.render().copy() if kind == "rgb" else r.render().astype(np.float32)
        if scene is None:
            self._last.pop((kind, camera), None)
        else:
            self._last[(kind, camera)] = (scene, img.copy())
        return img

    def intrinsics(self, camera: str) -> Intrinsics:
        return Intrinsics.from_model(self.model, camera, self.width, self.height)

    def views(self, data, cameras=CAMERAS) -> dict[str, np.ndarray]:
        return {c: self.rgb(data, c) for c in cameras}

    def close(self):
        for r in (self._rgb, self._depth):
            r.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _geom_fields(g) -> tuple:
    return tuple(v.tobytes() if isinstance(v, np.ndarray) else v
                 for v in (getattr(g, f) for f in dir(g) if not f.startswith("_")))


def scene_state(scene) -> tuple | None:
    """Everything of a ``mujoco.MjvScene`` that ``mjr_render`` draws from,
    as a value comparable with ``==``: the geoms in use (the first one field
    by field, the others as the bytes of their structs: the geom array is
    contiguous, so the memory from the first geom's ``size`` field to the
    ``size`` field one past the last geom holds every later geom whole), the
    lights in use and both GL cameras (copies of the structs, compared field
    by field), the render flags, the model transform and the frame. None for
    a scene with flexes or skins (their buffers are not compared) or with
    every geom slot used: such a scene is always rendered."""
    import ctypes

    n = int(scene.ngeom)
    if scene.nflex or scene.nskin or n >= scene.maxgeom:
        return None
    geoms = scene.geoms
    if n:
        a0 = geoms[0].size.__array_interface__["data"][0]
        stride = geoms[1].size.__array_interface__["data"][0] - a0
        block = ctypes.string_at(a0, n * stride)
        first = _geom_fields(geoms[0])
    else:
        block, first = b"", ()
    return (n, int(scene.nlight), first, block,
            [copy.copy(li) for li in scene.lights[:scene.nlight]], [copy.copy(c) for c in scene.camera],
            scene.flags.tobytes(), int(scene.enabletransform), scene.translate.tobytes(), scene.rotate.tobytes(),
            float(scene.scale), int(scene.stereo), int(scene.framewidth), scene.framergb.tobytes())


def camera_pose(model, data, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """World rotation (3, 3) (columns = camera x right, y up, z backward) and
    position (3,) of a camera, after ``mj_kinematics``/``mj_forward``."""
    import mujoco

    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    return data.cam_xmat[cid].reshape(3, 3).copy(), data.cam_xpos[cid].copy()


def project(points_world, R_world_cam, p_world_cam, K: Intrinsics):
    """Project world points (N, 3) to pixels (N, 2) and depth Z (N,).

    Camera frame point = (P - c) @ R; depth Z = -z; pixel u = cx + fx x/Z,
    v = cy - fy y/Z (image v grows downward)."""
    pc = (np.asarray(points_world) - p_world_cam) @ R_world_cam
    return project_pinhole(pc * _MJ_TO_CV, (K.fx, K.fy), (K.cx, K.cy))
