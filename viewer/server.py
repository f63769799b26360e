"""The viewer itself: a viser server that shows a reconstruction and a panel to look into it.

The scene: the fused cloud in its colours (at most ``--max-points``, every k-th point), the cameras
as frustums with their photo, the SfM points, the mesh. The panel: point size, a confidence
threshold (for clouds that carry one, as fused clouds do), what is shown; one view's photo, depth
and confidence maps and the fused points it contributed, picked from a list or by clicking its
frustum; and, while a command works (:mod:`viewer.live`), its progress and stage summaries.

Every method may be called from any thread (viser's handles are thread-safe; the viewer's own
state is behind one lock).
"""
from __future__ import annotations

import contextlib
import io
import threading

import numpy as np

from . import import_viser
from .config import ViewerConfig
from .content import Camera, Cloud, Content, has_depth, home_view, read_cloud, read_mesh, thumbnail, view_map

PENDING = (120, 120, 120)
"""Frustum colour of a view without a depth map (yet)."""
DONE = (255, 100, 0)
"""... of a view with its depth map."""
SELECTED = (200, 0, 200)
"""... of the view shown in the panel."""
THUMB = 192
"""Longer side, in pixels, of the photo drawn in a frustum."""
PANEL = 320
"""... of the pictures in the panel."""
FOV = np.deg2rad(50.0)
"""The viewer's vertical field of view at start."""
NONE = "(none)"


class Viewer:
    """A running viewer; :meth:`show` puts what a folder holds in it, :meth:`close` stops it."""

    def __init__(self, conf: ViewerConfig, title: str = "mvsrecon"):
        viser = import_viser()
        self.conf = conf
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner of its own; we print the URL
            self.server = viser.ViserServer(host=conf.host, port=conf.port, label=title, verbose=False)
        self._lock = threading.RLock()
        self.cameras: list[Camera] = []
        self.depth_root = None
        self.cloud: Cloud | None = None
        self._frustums: dict[str, object] = {}
        self._has_depth: set[str] = set()
        self._selected: str | None = None
        self._picked = False  # the user chose a view: the live run no longer moves the panel to its latest map
        self._cloud_handle = self._sparse_handle = self._mesh_handle = None
        self._homed = False
        self._build_panel()

    # ------------------------------------------------------------------ panel

    def _build_panel(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_layout="floating", control_width="medium", show_share_button=False,
                            show_logo=False)
        self._shown = gui.add_markdown("waiting for the reconstruction …")
        with gui.add_folder("Run", visible=False) as self._run_folder:
            self._progress = gui.add_markdown("")
            self._summaries = gui.add_markdown("")
        with gui.add_folder("Display"):
            self._size = gui.add_slider("point size", min=0.1, max=5.0, step=0.1, initial_value=0.6,
                                        hint="relative to the cloud's point spacing")
            self._min_conf = gui.add_slider("min confidence", min=0.0, max=1.0, step=0.05, initial_value=0.0,
                                            visible=False, hint="hide fused points below this confidence (--conf)")
            self._show_cams = gui.add_checkbox("cameras", True, visible=False)
            self._show_sparse = gui.add_checkbox("SfM points", False, visible=False)
            self._show_mesh = gui.add_checkbox("mesh", True, visible=False)
        with gui.add_folder("View", visible=False) as self._view_folder:
            self._views = gui.add_dropdown("view", [NONE], hint="or click a camera")
            self._view_text = gui.add_markdown("")
            blank = np.full((1, 1, 3), 255, np.uint8)
            self._photo = gui.add_image(blank, label="photo", visible=False)
            self._depth = gui.add_image(blank, label="depth", visible=False)
            self._confidence = gui.add_image(blank, label="confidence", visible=False)
        self._spacing = 0.01

        @self._size.on_update
        def _(_) -> None:
            if self._cloud_handle is not None:
                self._cloud_handle.point_size = self._point_size()

        @self._min_conf.on_update
        def _(_) -> None:
            self._draw_cloud()

        @self._show_cams.on_update
        def _(_) -> None:
            for handle in list(self._frustums.values()):
                handle.visible = self._show_cams.value

        @self._show_sparse.on_update
        def _(_) -> None:
            if self._sparse_handle is not None:
                self._sparse_handle.visible = self._show_sparse.value

        @self._show_mesh.on_update
        def _(_) -> None:
            if self._mesh_handle is not None:
                self._mesh_handle.visible = self._show_mesh.value

        @self._views.on_update
        def _(event) -> None:  # noqa: ANN001
            if self._views.value != NONE and self._views.value != self._selected:
                self._picked = event.client is not None or self._picked
                self.select(self._views.value)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = "localhost" if self.conf.host in ("0.0.0.0", "::") else self.conf.host
        return f"http://{host}:{self.port}"

    def set_progress(self, text: str) -> None:
        """Show ``text`` (markdown) as the running command's progress."""
        self._run_folder.visible = True
        self._progress.content = text

    def set_summaries(self, text: str) -> None:
        self._run_folder.visible = True
        self._summaries.content = text

    # ------------------------------------------------------------------ scene

    def show(self, content: Content) -> None:
        """Show everything ``content`` holds (cameras, SfM points, cloud, mesh)."""
        if content.cameras:
            self.show_cameras(content.cameras, content.depth_root)
        if content.sparse_xyz is not None:
            self.show_sparse(content.sparse_xyz, content.sparse_rgb)
        if content.cloud is not None:
            self.show_cloud(content.cloud)
        if content.mesh is not None:
            self.show_mesh(content.mesh)
        self._home()
        self._describe()

    def show_cameras(self, cameras: list[Camera], depth_root=None) -> None:  # noqa: ANN001
        """Frustums of ``cameras`` with their photos (replacing any shown), coloured by whether
        the depth workspace ``depth_root`` has their depth map."""
        from viser.transforms import SO3

        with self._lock:
            for name in set(self._frustums) - {c.name for c in cameras}:
                self._frustums.pop(name).remove()
            self.cameras, self.depth_root = list(cameras), depth_root
            self._has_depth = {c.name for c in cameras if has_depth(depth_root, c.name)}
            scale = self._frustum_scale()
            for cam in cameras:
                R = cam.T[:3, :3]
                handle = self.server.scene.add_camera_frustum(
                    f"/cameras/{_safe(cam.name)}", fov=cam.fov, aspect=cam.width / cam.height, scale=scale,
                    thickness=2.0, thickness_units="screen", color=self._colour(cam.name),
                    image=thumbnail(cam.image, THUMB), wxyz=SO3.from_matrix(R.T).wxyz, position=cam.center,
                    visible=self._show_cams.value)
                handle.on_click(lambda _event, name=cam.name: self._clicked(name))
                self._frustums[cam.name] = handle
            self._views.options = [NONE] + [c.name for c in cameras]
            self._show_cams.visible = self._view_folder.visible = bool(cameras)
        self._home()
        self._describe()

    def show_sparse(self, xyz: np.ndarray, rgb: np.ndarray | None) -> None:
        with self._lock:
            self._sparse_xyz = np.asarray(xyz, np.float32)
            colours = rgb if rgb is not None else np.full((len(xyz), 3), 160, np.uint8)
            self._sparse_handle = self.server.scene.add_point_cloud(
                "/sfm_points", self._sparse_xyz, np.asarray(colours, np.uint8), point_size=self._sparse_size(),
                point_shape="circle", precision="float32", point_shading="flat",
                visible=self._show_sparse.value or self.cloud is None)
            self._show_sparse.value = self._sparse_handle.visible
            self._show_sparse.visible = True
        self._home()
        self._describe()

    def show_cloud(self, path) -> Cloud:  # noqa: ANN001
        """Read the cloud at ``path`` (within the point budget) and show it."""
        views = len(self.cameras) if self.depth_root is not None else None
        cloud = read_cloud(path, self.conf.max_points, views)
        with self._lock:
            self.cloud = cloud
            if len(cloud.xyz) > 1:
                diagonal = float(np.linalg.norm(np.ptp(cloud.xyz, axis=0)))
                self._spacing = diagonal / np.sqrt(len(cloud.xyz)) or 0.01
            self._min_conf.visible = cloud.confidence is not None
            self._draw_cloud()
            if self._sparse_handle is not None and self._sparse_handle.visible:
                self._sparse_handle.visible = self._show_sparse.value = False
        self._home()
        self._describe()
        if self._selected:
            self.select(self._selected)  # its fused points are known now
        return cloud

    def _draw_cloud(self) -> None:
        with self._lock:
            cloud = self.cloud
            if cloud is None:
                return
            xyz, rgb = cloud.xyz, cloud.rgb
            if cloud.confidence is not None and self._min_conf.value > 0:
                keep = cloud.confidence >= self._min_conf.value
                xyz, rgb = xyz[keep], rgb[keep]
            self._cloud_handle = self.server.scene.add_point_cloud(
                "/cloud", xyz, rgb, point_size=self._point_size(), point_shape="square", precision="float32",
                point_shading="flat")

    def show_mesh(self, path) -> None:  # noqa: ANN001
        vertices, faces, _ = read_mesh(path)
        with self._lock:
            self._mesh_handle = self.server.scene.add_mesh_simple("/mesh", vertices, faces, color=(190, 190, 200),
                                                                  side="double", visible=self._show_mesh.value)
            self._show_mesh.visible = True

    def mark_depth(self, name: str) -> None:
        """View ``name`` has its depth map now: colour its frustum and, unless the user picked a
        view, show its maps in the panel."""
        with self._lock:
            self._has_depth.add(name)
            if name in self._frustums and name != self._selected:
                self._frustums[name].color = DONE
        if not self._picked:
            self.select(name)

    def refresh_depth(self) -> None:
        """Mark every view whose depth map is on disk now."""
        for cam in list(self.cameras):
            if cam.name not in self._has_depth and has_depth(self.depth_root, cam.name):
                self.mark_depth(cam.name)

    @property
    def has_sparse(self) -> bool:
        return self._sparse_handle is not None

    # ------------------------------------------------------------------ one view

    def _clicked(self, name: str) -> None:
        self._picked = True
        self.select(name)

    def select(self, name: str) -> None:
        """Show view ``name`` in the panel (photo, depth and confidence maps, fused points)."""
        with self._lock:
            cam = next((c for c in self.cameras if c.name == name), None)
            if cam is None:
                return
            previous, self._selected = self._selected, name
            if previous in self._frustums and previous != name:
                self._frustums[previous].color = self._colour(previous)
            if name in self._frustums:
                self._frustums[name].color = SELECTED
            if self._views.value != name:
                self._views.value = name
            lines = [f"**{name}**: {cam.width}×{cam.height} px"]
            if name in self._has_depth:
                lines.append("depth map: done")
            elif self.depth_root is not None:
                lines.append("depth map: not yet")
            cloud = self.cloud
            if cloud is not None and cloud.per_view is not None and self.depth_root is not None:
                index = [c.name for c in self.cameras].index(name)
                if index < len(cloud.per_view):
                    lines.append(f"fused points it contributed: {int(cloud.per_view[index]):,}")
            self._view_text.content = "  \n".join(lines)
            for handle, picture in ((self._photo, thumbnail(cam.image, PANEL)),
                                    (self._depth, view_map(self.depth_root, name, "depth", PANEL)),
                                    (self._confidence, view_map(self.depth_root, name, "confidence", PANEL))):
                if picture is not None:
                    handle.image = picture
                handle.visible = picture is not None

    # ------------------------------------------------------------------ helpers

    def _colour(self, name: str) -> tuple[int, int, int]:
        if name == self._selected:
            return SELECTED
        return DONE if name in self._has_depth else PENDING

    def _point_size(self) -> float:
        return float(self._spacing * self._size.value)

    def _sparse_size(self) -> float:
        return float(self._frustum_scale() * 0.03)

    def _frustum_scale(self) -> float:
        """7% of the median distance between the cameras and what they look at."""
        if not self.cameras:
            return 0.1
        _, look_at, _ = home_view(self.cameras, self._points())
        distance = np.median([np.linalg.norm(c.center - look_at) for c in self.cameras])
        return float(0.07 * distance) if distance > 0 else 0.1

    def _points(self) -> np.ndarray | None:
        if self.cloud is not None:
            return self.cloud.xyz
        return getattr(self, "_sparse_xyz", None)

    def _home(self) -> None:
        """Point the viewer's start camera at the scene, once there is something to look at (and
        again when the cameras or the cloud first arrive)."""
        with self._lock:
            points = self._points()
            stage = (bool(self.cameras), points is not None)
            if stage == self._homed or stage == (False, False):
                return
            self._homed = stage
            position, look_at, up = home_view(self.cameras, points)
            self.home = {"position": position, "look_at": look_at, "up": up, "fov": FOV}
            cam = self.server.initial_camera
            cam.fov = FOV
            cam.up = up
            cam.look_at = look_at
            cam.position = position
            self.server.scene.set_up_direction(tuple(float(u) for u in up))
            for client in self.server.get_clients().values():  # already connected: move them too
                client.camera.up_direction = up
                client.camera.position = position
                client.camera.look_at = look_at

    def _describe(self) -> None:
        with self._lock:
            parts = []
            if self.cloud is not None:
                parts.append(f"cloud: {self.cloud.kept}")
            if self.cameras:
                parts.append(f"cameras: {len(self.cameras)}")
            if getattr(self, "_sparse_xyz", None) is not None:
                parts.append(f"SfM points: {len(self._sparse_xyz):,}")
            if self._mesh_handle is not None:
                parts.append("mesh")
            if parts:
                self._shown.content = "  \n".join(parts)

    def close(self) -> None:
        """Stop the server (its threads end; connected browsers lose it)."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


def _safe(name: str) -> str:
    """A scene-tree node name for an image name (no slashes)."""
    return name.replace("/", "_")
