"""meshcat scenes of a plan: environment, object, contacts and forces as an animation.

A :class:`Scene` draws on a ``meshcat.Visualizer``. Every command it sends is also
recorded, the way the meshcat server keeps its scene tree, so that the same scene can be
written as ONE self-contained HTML file (meshcat's viewer JavaScript inlined, the commands
embedded as base64 msgpack) that plays with no server and no network
(:meth:`Scene.html`, :meth:`Scene.save_html`), or served live by a meshcat server
(``Scene(live=True)``; ``stocs-pin show RESULT --open``).

What is drawn (world frame, m; meshcat's scene root ``/meshcat``):

- ``environment/part_i``: meshes as triangle meshes, half-spaces as a large thin slab whose
  top face is the plane, boxes, spheres and capsules as their meshcat shapes.
- ``object``: the object's mesh (or, for a point-cloud object, its cloud) moving along the
  trajectory; its transform is animated, one key frame per time step.
- ``contacts/environment/step_t``: the environment contact points that carry force at
  step t (green) and their forces (green lines from the point along the force the
  environment applies *to the object*, length proportional to magnitude);
  ``contacts/robot/step_t`` likewise for the robot's patch (red), but drawn as the push
  arriving at the point (line from ``p - s f`` to ``p``, on the robot's side, outside the
  object, where a line into a translucent object would hide). Each group is visible
  only during its step.
- ``object/index_points/step_t`` (optional): every index point of one outer iteration,
  in the object frame, visible during its step (orange).
- robots: :meth:`Scene.add_robot` animates a Pinocchio model (``pin.Model`` + visual
  ``pin.GeometryModel`` + joint trajectory ``q``) with Pinocchio's ``MeshcatVisualizer``
  on the same visualizer and animation; :meth:`Scene.add_arm_plan` does it for an
  :class:`~stocs_pin.robot.ArmPlan` (``arm/...``, at the plan's base) and frames the camera
  on the arm and the object.

Animation time: step t is shown at ``t * seconds_per_step`` s (default the plan's ``dt``,
i.e. real time); meshcat interpolates poses between key frames. In the offline HTML, a
URL fragment ``#t=0.35`` pauses the animation at 0.35 s (used by the browser test and
handy for sharing a frame).
"""

from __future__ import annotations

import base64
import html as html_lib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = ["Scene", "SceneStyle", "scene_for_result"]

#: RGB colours (0xRRGGBB).
ENVIRONMENT_COLOR = 0xB8B8B8
OBJECT_COLOR = 0x3A7BD5
ENV_CONTACT_COLOR = 0x00A000
ROBOT_CONTACT_COLOR = 0xD00000
INDEX_POINT_COLOR = 0xFF8C00


class _SceneTree(dict):
    """The meshcat server's scene tree (``meshcat.servers.tree``): per path, the last
    object, its properties, transform and animation, as packed msgpack commands."""

    def __init__(self):
        super().__init__()
        self.object = None
        self.properties: list[bytes] = []
        self.transform = None
        self.animation = None

    def find(self, path: Sequence[str]) -> _SceneTree:
        node = self
        for name in path:
            node = node.setdefault(name, _SceneTree())
        return node

    def walk(self):
        yield self
        for child in self.values():
            yield from child.walk()


class _RecordingWindow:
    """A meshcat window that records every command (and forwards it to ``live``, a real
    ``meshcat.visualizer.ViewerWindow``, when given)."""

    def __init__(self, live=None):
        self.live = live
        self.tree = _SceneTree()

    def send(self, command) -> None:
        import umsgpack

        data = command.lower()
        packed = umsgpack.packb(data)
        path = [p for p in data.get("path", "").split("/") if p]
        kind = data["type"]
        # The same bookkeeping as meshcat's zmq server (servers/zmqserver.py).
        if kind == "set_object":
            node = self.tree.find(path)
            node.object, node.properties = packed, []
        elif kind == "set_transform":
            self.tree.find(path).transform = packed
        elif kind == "set_property":
            self.tree.find(path).properties.append(packed)
        elif kind == "set_animation":
            self.tree.animation = packed  # one animation for the whole scene
        elif kind == "delete":
            if path:
                self.tree.find(path[:-1]).pop(path[-1], None)
            else:
                self.tree = _SceneTree()
        if self.live is not None:
            self.live.send(command)

    def commands(self) -> list[bytes]:
        out = []
        for node in self.tree.walk():
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties)
            if node.transform is not None:
                out.append(node.transform)
        # The animation last (the meshcat server sends it first, with the root node): three.js
        # caches the last value it applied to each animated property, so a property set
        # after the animation is bound (a step's initial "visible") would never be updated.
        if self.tree.animation is not None:
            out.append(self.tree.animation)
        return out

    # What meshcat.Visualizer may call on its window.
    def open(self):
        if self.live is None:
            raise RuntimeError("an offline scene cannot be opened: use Scene(live=True) or save_html()")
        return self.live.open()

    def wait(self):
        """Block until a browser is connected to the live server."""
        if self.live is None:
            raise RuntimeError("an offline scene has no server to wait on")
        return self.live.wait()

    @property
    def web_url(self) -> str | None:
        return None if self.live is None else self.live.web_url


_SEEK_SCRIPT = """
(function () {
  // stocs_pin: '#t=SECONDS' in the URL pauses the animation at that time.
  function seekFromHash() {
    var m = /(?:^|[#&?])t=([-+0-9.eE]+)/.exec(window.location.hash);
    if (!m) { return; }
    var t = parseFloat(m[1]);
    viewer.animator.pause();
    viewer.animator.seek(t);
    viewer.animator.display_progress(t);
    viewer.set_dirty();
  }
  seekFromHash();
  window.addEventListener("hashchange", seekFromHash);
  window.stocs_pin_ready = true;
})();
"""


class SceneStyle:
    """Sizes of the drawn elements (m) and force scale.

    Attributes:
        point_size: diameter of contact-point markers, m.
        force_length: length of the largest force line of the plan, m (others in
            proportion); None: the object's size.
        object_opacity: opacity of the object (contacts show through it).
        slab_thickness: thickness of a half-space's slab, m.
    """

    def __init__(self, point_size: float = 0.006, force_length: float | None = None,
                 object_opacity: float = 0.55, slab_thickness: float = 0.01):
        for name, value in (("point_size", point_size), ("slab_thickness", slab_thickness)):
            if not value > 0:
                raise ValueError(f"SceneStyle.{name} must be > 0, got {value!r}")
        if force_length is not None and not force_length > 0:
            raise ValueError(f"SceneStyle.force_length must be > 0 or None, got {force_length!r}")
        if not 0 < object_opacity <= 1:
            raise ValueError(f"SceneStyle.object_opacity must be in (0, 1], got {object_opacity!r}")
        self.point_size = float(point_size)
        self.force_length = force_length
        self.object_opacity = float(object_opacity)
        self.slab_thickness = float(slab_thickness)


class Scene:
    """A meshcat scene with one animation (see the module docstring).

    Args:
        n_steps, seconds_per_step: the animation's time grid: step t is at
            ``t * seconds_per_step`` s.
        live: also start a meshcat server (``meshcat.Visualizer()``) and draw there;
            :meth:`url` then gives its address. Default False: offline, nothing is started.
        visualizer: draw on this existing ``meshcat.Visualizer`` instead (its window is
            wrapped so the scene stays recordable).
    """

    def __init__(self, n_steps: int, seconds_per_step: float, *, live: bool = False, visualizer=None):
        import meshcat
        import meshcat.animation

        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        if not (np.isfinite(seconds_per_step) and seconds_per_step > 0):
            raise ValueError(f"seconds_per_step must be > 0, got {seconds_per_step!r}")
        self.n_steps = int(n_steps)
        self.seconds_per_step = float(seconds_per_step)
        if visualizer is not None:
            self.window = _RecordingWindow(visualizer.window)
            root = visualizer.path
        else:
            live_window = meshcat.Visualizer().window if live else None
            self.window = _RecordingWindow(live_window)
            root = None
        self.vis = meshcat.Visualizer(window=self.window)
        if root is not None:
            self.vis.path = root
        # Key frames are step indices: fps = 1 / seconds_per_step (meshcat passes a float
        # fps to three.js, which divides the key times by it).
        self.animation = meshcat.animation.Animation(default_framerate=1.0 / self.seconds_per_step)
        self._published = False
        self.camera_target, self.camera_offset = np.zeros(3), np.array([3.0, 0.0, 1.0])  # meshcat's default
        # Everything is drawn under one root node, shifted by set_camera so that the
        # camera's orbit centre (the world origin, in this meshcat viewer) is the plan's.
        self.root = self.vis["stocs_pin"]
        self.object_positions = np.zeros((0, 3))  # world, m (add_object)
        self._environment = None
        self.vis["/Axes"].set_property("visible", False)
        self.vis["/Grid"].set_property("visible", False)

    # ------------------------------------------------------------------ time
    @property
    def duration(self) -> float:
        """Animation length, s."""
        return (self.n_steps - 1) * self.seconds_per_step

    def time_of_step(self, t: int) -> float:
        return t * self.seconds_per_step

    def _frame(self, t: int):
        return self.animation.at_frame(self.root, t)

    def _visible_only_at(self, path: str, t: int) -> None:
        """Animate ``visible`` so that ``path`` shows during step t only (discrete keys).

        No static ``visible`` is set besides: three.js skips writing a property whose value
        equals the one it last wrote, so a second writer would leave stale visibility (a
        meshcat server replays its animation before the objects to a new browser)."""
        if t > 0:
            self._frame(0)[path].set_property("visible", "boolean", False)
        self._frame(t)[path].set_property("visible", "boolean", True)
        if t + 1 < self.n_steps:
            self._frame(t + 1)[path].set_property("visible", "boolean", False)

    # ------------------------------------------------------------------ content
    def add_environment(self, parts, around: np.ndarray | None = None, style: SceneStyle | None = None):
        """Draw the environment parts (:class:`~stocs_pin.tasks.EnvironmentPart`).

        ``around``: (n, 3) world points the slab of a half-space must extend under
        (default: a 2 m square about the origin).
        """
        import meshcat.geometry as g

        from ..geometry.sdf import Box, Capsule, HalfSpace, Sphere

        style = style or SceneStyle()
        self._environment = (list(parts), around, style)  # redrawn around an arm (add_arm_plan)
        material = g.MeshLambertMaterial(color=ENVIRONMENT_COLOR)
        for i, part in enumerate(parts):
            node = self.root["environment"][f"part_{i}"]
            sdf = part.sdf
            if part.mesh is not None:
                node.set_object(_faceted(part.mesh), material)
            elif isinstance(sdf, HalfSpace):
                self._slab(node, sdf, around, style.slab_thickness, material)
            elif isinstance(sdf, Box):
                node.set_object(g.Box((2 * sdf.half_extents).tolist()), material)
                node.set_transform(pin.SE3(sdf.rotation, sdf.translation).homogeneous)
            elif isinstance(sdf, Sphere):
                node.set_object(g.Sphere(sdf.radius), material)
                node.set_transform(pin.SE3(np.eye(3), sdf.center).homogeneous)
            elif isinstance(sdf, Capsule):
                self._capsule(node, sdf, material)
            else:
                raise ValueError(f"environment part {i} ({part.kind!r}, {type(sdf).__name__}) cannot be drawn")

    @staticmethod
    def _slab(node, plane, around, thickness: float, material) -> None:
        import meshcat.geometry as g

        n = plane.normal
        rotation = _rotation_z_to(n)
        if around is None or len(around) == 0:
            centre_in_plane, half = np.zeros(3), 1.0
        else:
            pts = np.asarray(around, dtype=np.float64)
            projected = pts - np.outer(pts @ n - plane.offset, n)
            centre_in_plane = 0.5 * (projected.min(axis=0) + projected.max(axis=0))
            half = max(0.25, 1.5 * float(np.max(np.linalg.norm(projected - centre_in_plane, axis=1))))
        # Project the centre onto the plane; the slab lies below it (inside the solid).
        centre = centre_in_plane - (centre_in_plane @ n - plane.offset) * n - 0.5 * thickness * n
        node.set_object(g.Box([2 * half, 2 * half, thickness]), material)
        node.set_transform(pin.SE3(rotation, centre).homogeneous)

    @staticmethod
    def _capsule(node, capsule, material) -> None:
        import meshcat.geometry as g

        axis = capsule.p1 - capsule.p0
        length = float(np.linalg.norm(axis))
        for name, centre in (("cap0", capsule.p0), ("cap1", capsule.p1)):
            node[name].set_object(g.Sphere(capsule.radius), material)
            node[name].set_transform(pin.SE3(np.eye(3), centre).homogeneous)
        if length > 0:
            # meshcat's cylinder runs along its local y axis.
            rotation = _rotation_z_to(axis / length) @ pin.rpy.rpyToMatrix(np.pi / 2, 0.0, 0.0)
            node["body"].set_object(g.Cylinder(length, capsule.radius), material)
            node["body"].set_transform(pin.SE3(rotation, 0.5 * (capsule.p0 + capsule.p1)).homogeneous)

    def add_object(self, placements: Sequence[pin.SE3], mesh=None, points: np.ndarray | None = None,
                   style: SceneStyle | None = None) -> None:
        """The object (its ``mesh``, else its ``points`` in the object frame) animated along
        ``placements`` (oMb, one per step)."""
        import meshcat.geometry as g

        style = style or SceneStyle()
        if len(placements) != self.n_steps:
            raise ValueError(f"placements must have {self.n_steps} entries (one per step), got {len(placements)}")
        node = self.root["object"]
        if mesh is not None:
            material = g.MeshLambertMaterial(color=OBJECT_COLOR, opacity=style.object_opacity,
                                             transparent=style.object_opacity < 1)
            node["mesh"].set_object(_faceted(mesh), material)
        elif points is not None:
            cloud = np.asarray(points, dtype=np.float32)
            node["mesh"].set_object(g.Points(_colored_points(cloud, OBJECT_COLOR),
                                             g.PointsMaterial(size=0.5 * style.point_size)))
        else:
            raise ValueError("add_object needs a mesh or a point cloud")
        node.set_transform(placements[0].homogeneous)
        for t, oMb in enumerate(placements):
            self._frame(t)["object"].set_transform(oMb.homogeneous)
        self.object_positions = np.array([oMb.translation for oMb in placements])

    def add_contacts(self, group: str, points: Sequence[np.ndarray], forces: Sequence[np.ndarray], color: int,
                     force_scale: float, style: SceneStyle | None = None, arriving: bool = False) -> None:
        """Per step t, ``points[t]`` (n_t, 3) world markers and force lines
        ``p -> p + force_scale f`` (``forces[t]`` (n_t, 3) N, applied to the object), or with
        ``arriving`` ``p - force_scale f -> p`` (the push drawn on the pusher's side),
        visible during step t only. ``force_scale`` in m/N."""
        import meshcat.geometry as g

        style = style or SceneStyle()
        if len(points) != self.n_steps or len(forces) != self.n_steps:
            raise ValueError(f"points and forces need {self.n_steps} entries, got {len(points)} and {len(forces)}")
        for t, (p, f) in enumerate(zip(points, forces)):
            path = f"contacts/{group}/step_{t:03d}"
            node = self.root[path]
            p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
            f = np.asarray(f, dtype=np.float64).reshape(-1, 3)
            if len(p):
                node["points"].set_object(g.Points(_colored_points(p, color), g.PointsMaterial(size=style.point_size)))
                ends = np.empty((2 * len(p), 3))
                ends[0::2], ends[1::2] = (p - force_scale * f, p) if arriving else (p, p + force_scale * f)
                node["forces"].set_object(g.LineSegments(
                    g.PointsGeometry(ends.T.astype(np.float32)), g.LineBasicMaterial(color=color, linewidth=2)))
            self._visible_only_at(path, t)

    def add_index_points(self, cloud: np.ndarray, index_sets: Sequence[np.ndarray],
                         style: SceneStyle | None = None) -> None:
        """Per step t, the cloud points ``cloud[index_sets[t]]`` (object frame) moving with
        the object, visible during step t only."""
        import meshcat.geometry as g

        style = style or SceneStyle()
        for t, idx in enumerate(index_sets):
            path = f"object/index_points/step_{t:03d}"
            pts = np.asarray(cloud, dtype=np.float32)[np.asarray(idx, dtype=np.int64)]
            if len(pts):
                self.root[path].set_object(g.Points(_colored_points(pts, INDEX_POINT_COLOR),
                                                    g.PointsMaterial(size=0.7 * style.point_size)))
            self._visible_only_at(path, t)

    def add_robot(self, model: pin.Model, visual_model: pin.GeometryModel, q: np.ndarray,
                  name: str = "robot") -> None:
        """Animate a Pinocchio robot along the joint trajectory ``q`` (T, nq), one row per
        step, with Pinocchio's ``MeshcatVisualizer`` on this scene's visualizer."""
        from pinocchio.visualize import MeshcatVisualizer

        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape != (self.n_steps, model.nq):
            raise ValueError(f"q must have shape ({self.n_steps}, {model.nq}) (steps, model.nq), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q must be finite")
        viz = MeshcatVisualizer(model, None, visual_model)
        viz.initViewer(viewer=self.root)
        viz.loadViewerModel(rootNodeName=name)
        viz.display(q[0])
        for t in range(self.n_steps):
            # MeshcatVisualizer.display sets one transform per geometry on its viewer:
            # pointed at an animation frame, it writes key frames instead.
            viz.viewer = self._frame(t)
            viz.display(q[t])
        viz.viewer = self.root

    def add_arm_plan(self, plan, arm=None, *, frame_camera: bool = True, name: str = "arm") -> None:
        """Animate an :class:`~stocs_pin.robot.ArmPlan` (its joint path ``plan.q`` at its
        base ``plan.base``) on this scene's timeline.

        ``arm`` is the :class:`~stocs_pin.robot.Arm` it was mapped onto (default
        ``Arm.load(plan.robot)``, an example-robot-data name). ``frame_camera`` moves the
        camera so that the arm over the whole plan and the object's path are in view,
        looking across the line from the base to the object (the arm beside the object,
        not in front of it)."""
        if arm is None:
            from ..robot import Arm

            arm = Arm.load(plan.robot)
        if arm.name != plan.robot or arm.tool_frame != plan.tool_frame:
            raise ValueError(f"the arm plan is for robot {plan.robot!r} (tool {plan.tool_frame!r}), "
                             f"not {arm.name!r} (tool {arm.tool_frame!r})")
        model, visual, _ = arm.placed_models(plan.base)
        self.add_robot(model, visual, plan.q, name=name)
        data = model.createData()
        points = [plan.base.translation]
        for q in plan.q:  # joint origins (not the universe's: the world origin) and the tool
            pin.framesForwardKinematics(model, data, q)
            points += [data.oMi[j].translation.copy() for j in range(1, model.njoints)]
            points.append(data.oMf[arm.tool_frame_id].translation.copy())
        points = np.vstack([np.array(points), self.object_positions])
        if self._environment is not None:
            # Half-space slabs extend under the arm's base too (drawn again, same nodes).
            parts, around, style = self._environment
            around = points if around is None else np.vstack([np.asarray(around, float), points])
            self.add_environment(parts, around=around, style=style)
        if frame_camera:
            self.frame_camera_on(points, side_of=plan.base.translation)

    def frame_camera_on(self, points: np.ndarray, side_of: np.ndarray | None = None,
                        fov_deg: float = 75.0) -> None:
        """Aim the camera so that every world point in ``points`` (N, 3) is in view: at their
        bounding box centre, from 1.25 x the distance at which their bounding sphere fills
        the vertical field of view (meshcat's 75 deg). With ``side_of`` (a world point, e.g.
        a robot base), the view direction is horizontal-perpendicular to the line from it
        to the object's path (of the two sides, the one nearer the default view), 25 deg
        down."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre = 0.5 * (lo + hi)
        radius = max(float(np.max(np.linalg.norm(points - centre, axis=1))), 1e-3)
        direction = np.array([0.45, -0.8, 0.5])
        if side_of is not None:
            # Across the line from side_of to the object (the points' centre without one).
            middle = (0.5 * (self.object_positions.min(axis=0) + self.object_positions.max(axis=0))
                      if len(self.object_positions) else centre)
            u = middle[:2] - np.asarray(side_of, dtype=float)[:2]
            if np.linalg.norm(u) > 1e-9:
                perp = np.array([-u[1], u[0]]) / np.linalg.norm(u)
                if perp @ direction[:2] < 0:
                    perp = -perp
                direction = np.array([perp[0], perp[1], np.tan(np.radians(25.0))])
        direction /= np.linalg.norm(direction)
        distance = 1.25 * radius / np.sin(np.radians(fov_deg) / 2)
        self.set_camera(centre, distance * direction)

    def set_camera(self, target: np.ndarray, offset: np.ndarray) -> None:
        """Orbit the default camera about ``target`` (world, m), looking from
        ``target + offset``.

        This meshcat viewer orbits about the scene origin, so the drawing is shifted by
        ``-target`` instead (world coordinates of the plan are unchanged under the
        ``stocs_pin`` node)."""
        target, offset = np.asarray(target, float), np.asarray(offset, float)
        self.camera_target, self.camera_offset = target, offset
        self.root.set_transform(pin.SE3(np.eye(3), -target).homogeneous)
        # The camera's own node is y-up (three.js): world (x, y, z) -> (x, z, -y).
        self.vis["/Cameras/default/rotated/<object>"].set_property(
            "position", [float(offset[0]), float(offset[2]), float(-offset[1])])

    def publish(self, play: bool = True) -> None:
        """Send the animation (after everything is added; sending again replaces it)."""
        self.vis.set_animation(self.animation, play=play, repetitions=1)
        self._published = True

    # ------------------------------------------------------------------ output
    def url(self) -> str | None:
        """The live server's URL (``live=True``), else None."""
        return self.window.web_url

    def close(self) -> None:
        """Stop the live meshcat server this scene started (nothing for an offline scene)."""
        proc = getattr(self.window.live, "server_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(10)

    def html(self) -> str:
        """ONE self-contained HTML page: meshcat's viewer JavaScript inlined and the scene
        embedded; it plays with no server and no network. ``#t=SECONDS`` in the URL
        pauses at that time."""
        if not self._published:
            self.publish()
        js = (_viewer_root() / "main.min.js").read_text(encoding="utf-8")
        # '</script' inside the inlined code would end the script element early.
        js = js.replace("</script", "<\\/script")
        commands = ",\n".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in self.window.commands())
        return _PAGE.format(mainminjs=js, commands=commands, seek=_SEEK_SCRIPT)

    def save_html(self, path) -> Path:
        """Write :meth:`html` to ``path`` atomically; returns the path."""
        from ..fileio import atomic_write

        path = Path(path)
        text = self.html().encode("utf-8")
        atomic_write(path, lambda f: f.write(text))
        return path

    def jupyter(self, height: int = 420):
        """An ``IPython.display.HTML`` iframe with the offline page (works without server)."""
        from IPython.display import HTML

        return HTML(f'<div style="height: {int(height)}px; width: 100%; resize: both; overflow: hidden">'
                    f'<iframe srcdoc="{html_lib.escape(self.html(), quote=True)}" '
                    f'style="width: 100%; height: 100%; border: none"></iframe></div>')


_PAGE = """<!DOCTYPE html>
<html>
<head><meta charset="utf-8"><title>stocs_pin plan (meshcat)</title>
<style>body {{ margin: 0; }} #meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}</style>
</head>
<body>
<div id="meshcat-pane"></div>
<script>
{mainminjs}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
(function () {{
  // The scene, as the meshcat server would send it (msgpack, base64), applied synchronously.
  var commands = [
{commands}
  ];
  for (var i = 0; i < commands.length; i++) {{
    var raw = atob(commands[i]);
    var bytes = new Uint8Array(raw.length);
    for (var j = 0; j < raw.length; j++) {{ bytes[j] = raw.charCodeAt(j); }}
    viewer.handle_command_bytearray(bytes);
  }}
}})();
{seek}
</script>
</body>
</html>
"""


def _viewer_root() -> Path:
    import meshcat

    return Path(meshcat.__file__).resolve().parent / "viewer" / "dist"


def _faceted(mesh):
    """A meshcat mesh in which every face has its own three vertices, so that three.js
    shades each face with its own normal. With shared vertices it averages the normals of
    the faces about each vertex: a floor and a wall meeting at a crease then shade as one
    smooth surface, and the crease (or a box's edge) is not seen."""
    import meshcat.geometry as g

    corners = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)].reshape(-1, 3)
    return g.TriangularMeshGeometry(corners, np.arange(len(corners)).reshape(-1, 3))


def _colored_points(points: np.ndarray, color: int):
    """A meshcat ``PointsGeometry`` of (n, 3) points, all of one 0xRRGGBB colour (meshcat's
    points material takes its colours from the vertices)."""
    import meshcat.geometry as g

    rgb = np.array([(color >> 16) & 255, (color >> 8) & 255, color & 255], dtype=np.float32) / 255.0
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return g.PointsGeometry(pts.T, color=np.repeat(rgb[:, None], len(pts), axis=1))


def _rotation_z_to(n: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector ``n``."""
    n = np.asarray(n, dtype=np.float64) / np.linalg.norm(n)
    return pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), n).matrix()


def _parts_of(sdf) -> list:
    """Drawable parts of an environment SDF of a task built without ``environment_parts``
    (primitives and unions of them; a grid without its mesh cannot be drawn)."""
    from ..geometry.sdf import Union
    from ..tasks import EnvironmentPart

    if isinstance(sdf, Union):
        return [p for part in sdf.parts for p in _parts_of(part)]
    if type(sdf).__name__ == "GridSDF":
        import warnings

        warnings.warn("a grid SDF environment without its mesh is not drawn (give the task its "
                      "environment_parts)", stacklevel=3)
        return []
    return [EnvironmentPart(type(sdf).__name__.lower(), sdf)]


def scene_for_result(task, result, *, index_iteration: int | None = None, seconds_per_step: float | None = None,
                     live: bool = False, visualizer=None, style: SceneStyle | None = None,
                     force_threshold: float = 1e-6) -> Scene:
    """The scene of a solved ``task`` (:class:`~stocs_pin.tasks.Task`) and its ``result``
    (:class:`~stocs_pin.stocs.StocsResult`): environment, animated object, active
    environment contacts (force above ``force_threshold`` N) and robot contacts with force
    lines, and, with ``index_iteration`` k (1-based outer iteration), that iteration's
    index points. Call :meth:`Scene.add_arm_plan` (or :meth:`Scene.add_robot`) for an arm, then :meth:`Scene.html` or
    :meth:`Scene.publish`."""
    style = style or SceneStyle()
    n_steps = len(result.pose_array)
    scene = Scene(n_steps, seconds_per_step or task.problem.dt, live=live, visualizer=visualizer)
    poses = result.poses
    positions = np.array([p.translation for p in poses])
    scene.add_environment(task.environment_parts or _parts_of(task.problem.environment), around=positions,
                          style=style)
    scene.add_object(poses, mesh=task.mesh, points=None if task.mesh is not None else task.points, style=style)
    active = result.active_contacts(force_threshold)
    env_points = [a[0] for a in active]
    env_forces = [a[1] for a in active]
    robot_forces = [f for f in result.robot_forces]
    largest = max([float(np.max(np.linalg.norm(f, axis=1))) for f in env_forces + robot_forces if len(f)] or [1.0])
    force_length = style.force_length or task.problem.body.size
    scale = force_length / max(largest, 1e-12)
    scene.add_contacts("environment", env_points, env_forces, ENV_CONTACT_COLOR, scale, style)
    if result.robot_points.shape[1]:
        scene.add_contacts("robot", list(result.robot_points), robot_forces, ROBOT_CONTACT_COLOR, scale, style,
                           arriving=True)
    if index_iteration is not None:
        k = int(index_iteration)
        if not 1 <= k <= len(result.index_history):
            raise ValueError(f"index_iteration must be in 1..{len(result.index_history)}, got {index_iteration!r}")
        scene.add_index_points(result.solver_cloud(task.points), result.index_history[k - 1], style)
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    size = task.problem.body.size
    span = max(float(np.linalg.norm(hi - lo)), size)
    scene.set_camera(0.5 * (lo + hi), np.array([0.45, -0.8, 0.5]) * max(1.2 * span, 2.5 * size))
    return scene
