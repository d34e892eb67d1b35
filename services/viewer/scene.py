"""The page: a viser server whose scene and panel mirror the :class:`~aerotwin.viewer.twin.Twin`.

Scene tree (every parent exists before its children, as viser's client requires):

    /f_{fleet}                       one frame per fleet; hidden when another fleet is selected
    /f_{fleet}/t_{tile}              one frame per point tile, at the tile's corner; hidden under a mesh
    /f_{fleet}/t_inbox/i{k}          the newest points, one node per update (filed into tiles a few updates later)
    /f_{fleet}/t_{tile}/c{k}         one point-cloud node per chunk, points relative to the corner (float16 is
                                     then precise to 1.6 cm or better over a 20 m tile, half the bytes of float32)
    /f_{fleet}/m_{tile}              one mesh per mesh tile, replaced by each new version
    /f_{fleet}/d_{drone}, tr_{drone} each drone (a sphere in its colour) and its trajectory

viser keeps every node's latest state and replays it to a browser that connects later, so a late-joining
page gets the current twin without any work here. All viser calls are made from the viewer's own threads (the
points update thread, the mesh subscription's worker, the render timer); viser's event loop only sends the
messages they queue. GUI callbacks (on viser's threads) only record what was asked (`pending`); the render timer
does the work.
"""

from __future__ import annotations

import functools
import logging
import threading
from typing import Any

import numpy as np

from .tiles import INBOX, DropChunk, PutChunk
from .twin import PutMesh, TileVisibility, Twin

log = logging.getLogger(__name__)

MESH_COLOR = (176, 184, 196)  # a light concrete grey when a tile has no vertex colours
ALL_FLEETS = "all fleets"


def _cache_viser_prop_hints() -> None:
    """viser 1.1.1 runs ``typing.get_type_hints`` once per new handle (a per-instance cached_property), about
    1 ms of a point-cloud node's ~2 ms on this machine; the hints depend only on the props class, so cache them
    per class. A viser without that attribute is left alone (only the speed-up is lost)."""
    import typing

    from viser import _assignable_props_api as api

    base = getattr(api, "AssignablePropsBase", None)
    if base is None or not isinstance(base.__dict__.get("_prop_hints"), functools.cached_property):
        return
    cache: dict[type, dict] = {}

    def hints(self):  # noqa: ANN001 - viser's handle
        cls = type(self._impl.props)
        if cls not in cache:
            cache[cls] = typing.get_type_hints(cls)
        return cache[cls]

    base._prop_hints = property(hints)


class Page:
    """The viser server, its scene handles and its panel."""

    def __init__(self, host: str, port: int, point_size: float):
        import viser  # lazy: `aerotwin viewer --help` must not pay for it

        _cache_viser_prop_hints()

        self.server = viser.ViserServer(host=host, port=port, label="aerotwin — live twin", verbose=False)
        self.port = self.server.get_port() if hasattr(self.server, "get_port") else port
        self.point_size = point_size
        self.server.scene.set_up_direction("+z")
        self.server.initial_camera.position = (-60.0, -60.0, 70.0)
        self.server.initial_camera.look_at = (30.0, 30.0, 0.0)
        self._frames: dict[str, Any] = {}
        self._nodes: dict[str, Any] = {}
        self._lo = np.full(3, np.inf)  # bounding box of every point sent, for framing the camera
        self._hi = np.full(3, -np.inf)
        self._framed_extent = 0.0
        self._selected = ALL_FLEETS
        self._show_meshes = True
        self.pending: dict[str, Any] = {}  # control -> requested value, applied by the render timer
        self._pending_lock = threading.Lock()

        gui = self.server.gui
        self.bus_md = gui.add_markdown("**Bus:** starting …")
        self.fleet_dd = gui.add_dropdown("Fleet", (ALL_FLEETS,), initial_value=ALL_FLEETS)
        self.color_dd = gui.add_dropdown("Colour points by", ("height", "drone"), initial_value="height")
        self.show_mesh_cb = gui.add_checkbox("Show mesh tiles", True)
        self.mesh_cb = gui.add_checkbox("Meshes replace points", True, hint="hide a tile's raw points under its mesh")
        self.stats_md = gui.add_markdown("")
        with gui.add_folder("Drones"):
            self.drones_md = gui.add_markdown("none yet")
        with gui.add_folder("Trainer"):
            self.trainer_md = gui.add_markdown("no metrics yet")
        with gui.add_folder("Service health"):
            self.health_md = gui.add_markdown("no heartbeats yet")
        self.fleet_dd.on_update(lambda _: self._ask("fleet", self.fleet_dd.value))
        self.color_dd.on_update(lambda _: self._ask("color_by", self.color_dd.value))
        self.show_mesh_cb.on_update(lambda _: self._ask("show_meshes", bool(self.show_mesh_cb.value)))
        self.mesh_cb.on_update(lambda _: self._ask("meshes", bool(self.mesh_cb.value)))

    def _ask(self, what: str, value: Any) -> None:
        with self._pending_lock:
            self.pending[what] = value

    def take_pending(self) -> dict[str, Any]:
        with self._pending_lock:
            out, self.pending = self.pending, {}
        return out

    # ---------------------------------------------------------------- scene operations
    def _fleet_frame(self, fleet: str) -> str:
        name = f"/f_{fleet}"
        if name not in self._frames:
            self._frames[name] = self.server.scene.add_frame(
                name, show_axes=False, visible=self._selected in (ALL_FLEETS, fleet))
            options = (ALL_FLEETS, *sorted(n[3:] for n in self._frames if n.count("/") == 1))
            self.fleet_dd.options = options
        return name

    def _tile_frame(self, fleet: str, tile: str, origin: np.ndarray | None = None) -> str:
        name = f"{self._fleet_frame(fleet)}/t_{tile}"
        if name not in self._frames:
            self._frames[name] = self.server.scene.add_frame(
                name, show_axes=False, position=tuple(float(x) for x in (origin if origin is not None else (0, 0, 0))))
        return name

    def apply(self, ops: list[tuple[str, Any]]) -> None:
        """Apply (fleet, operation) pairs in order, as one atomic update in the browser (no flicker on merges)."""
        if not ops:
            return
        with self.server.atomic():
            for fleet, op in ops:
                if isinstance(op, PutChunk):
                    if len(op.points):
                        self._lo = np.minimum(self._lo, op.origin + op.points.min(axis=0))
                        self._hi = np.maximum(self._hi, op.origin + op.points.max(axis=0))
                    inbox = op.tile == INBOX  # its frame sits at the world origin, each node at its own
                    name = f"{self._tile_frame(fleet, op.tile, None if inbox else op.origin)}/{op.chunk}"
                    self._nodes[name] = self.server.scene.add_point_cloud(
                        name, op.points, op.colors, point_size=self.point_size, precision=op.precision,
                        point_shape="square", point_shading="flat",
                        position=tuple(float(x) for x in op.origin) if inbox else (0.0, 0.0, 0.0))
                elif isinstance(op, DropChunk):
                    node = self._nodes.pop(f"/f_{fleet}/t_{op.tile}/{op.chunk}", None)
                    if node is not None:
                        node.remove()
                elif isinstance(op, TileVisibility):
                    self._frames[self._tile_frame(fleet, op.tile)].visible = op.visible
                elif isinstance(op, PutMesh):
                    self._put_mesh(fleet, op)
                else:
                    raise TypeError(f"unknown scene operation {op!r}")

    def _frame(self) -> None:
        """Aim the 'initial' camera (what a page opening later starts with) at everything sent so far, whenever
        the scene grew by a tenth; pages already open are moved only the first time (then the user steers)."""
        if not np.isfinite(self._lo).all():
            return
        extent = float(np.max(self._hi - self._lo))
        if self._framed_extent and extent < 1.1 * self._framed_extent:
            return
        first = self._framed_extent == 0.0
        self._framed_extent = max(extent, 1.0)
        center = (self._lo + self._hi) / 2
        look = (float(center[0]), float(center[1]), float(self._lo[2]))
        d = 0.7 * self._framed_extent + 20.0
        eye = (look[0] - 0.6 * d, look[1] - 0.6 * d, look[2] + 0.55 * d)
        self.server.initial_camera.look_at = look
        self.server.initial_camera.position = eye
        if first:
            for client in self.server.get_clients().values():
                client.camera.look_at = look
                client.camera.position = eye

    def _put_mesh(self, fleet: str, m: PutMesh) -> None:
        name = f"{self._fleet_frame(fleet)}/m_{m.tile}"
        if m.colors is not None and len(m.colors) == len(m.vertices):
            import trimesh  # lazy: only for vertex-coloured tiles

            tm = trimesh.Trimesh(m.vertices, m.triangles, vertex_colors=m.colors, process=False)
            node = self.server.scene.add_mesh_trimesh(name, tm, visible=self._show_meshes)
        else:
            node = self.server.scene.add_mesh_simple(name, m.vertices, m.triangles, color=MESH_COLOR,
                                                     side="double", flat_shading=True, visible=self._show_meshes,
                                                     cast_shadow=False, receive_shadow=False)
        self._nodes[name] = node  # same name: viser replaces the previous version of this tile

    def select_fleet(self, fleet: str) -> None:
        self._selected = fleet
        for name, frame in self._frames.items():
            if name.count("/") == 1:
                frame.visible = fleet in (ALL_FLEETS, name[3:])

    def show_meshes(self, on: bool) -> None:
        self._show_meshes = on
        for name, node in self._nodes.items():
            if "/m_" in name:
                node.visible = on

    # ---------------------------------------------------------------- periodic refresh
    def render(self, twin: Twin, bus_ok: bool, bus_why: str, now: float, stale_s: float) -> None:
        """Drones, trajectories and the panel, from the twin (the caller holds the twin's lock)."""
        self._frame()
        with self.server.atomic():
            for fname, f in twin.fleets.items():
                for drone, track in f.tracks.items():
                    if not track.updated:
                        continue
                    track.updated = False
                    base = self._fleet_frame(fname)
                    key = f"{base}/d_{drone}"
                    color = twin.drone_color(fname, drone)
                    if key not in self._nodes:
                        self._nodes[key] = self.server.scene.add_icosphere(key, radius=0.6, color=color,
                                                                           position=tuple(track.position))
                    else:
                        self._nodes[key].position = tuple(float(x) for x in track.position)
                    seg = track.segments()
                    if len(seg):
                        self._nodes[f"{base}/tr_{drone}"] = self.server.scene.add_line_segments(
                            f"{base}/tr_{drone}", seg.astype(np.float32), color, thickness=2.0,
                            thickness_units="screen")
        self._panel(twin, bus_ok, bus_why, now, stale_s)

    def _panel(self, twin: Twin, bus_ok: bool, bus_why: str, now: float, stale_s: float) -> None:
        if bus_ok:
            bus = f"**Bus:** connected — {bus_why}"
        else:
            bus = (f"<span style='color:#c00'>**BUS UNREACHABLE** — {bus_why}.</span> "
                   "The scene below is what arrived before; nothing new will appear until the bus is back.")
        self._set(self.bus_md, bus)
        s = twin.stats()
        self._set(self.stats_md,
                  f"Points shown **{s['points_shown']:,}** of {s['points_received']:,} received · "
                  f"tiles {s['tiles']} · chunks {s['chunks']} · mesh tiles **{s['mesh_tiles']}** · "
                  f"drones {s['drones']}")
        lines = []
        for fname, f in sorted(twin.fleets.items()):
            for drone, tr in sorted(f.tracks.items()):
                p = tr.position
                age = now - tr.seen
                lines.append(f"- {fname}/{drone}: ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m"
                             + (f" — silent {age:.0f} s" if age > stale_s else ""))
        self._set(self.drones_md, "\n".join(lines) or "none yet")
        lines = []
        for fname, f in sorted(twin.fleets.items()):
            m = f.metrics
            if m is None:
                continue
            parts = [f"step {m.global_step:,}", f"episodes {m.episodes}", f"ε {m.epsilon:.3f}",
                     f"{m.steps_per_s:.0f} steps/s"]
            if m.episode_reward is not None:
                parts.append(f"last reward {m.episode_reward:.1f}")
            if m.loss is not None:
                parts.append(f"loss {m.loss:.4f}")
            lines.append(f"- **{fname}**: " + ", ".join(parts))
        self._set(self.trainer_md, "\n".join(lines) or "no metrics yet")
        # restarts: the launcher's heartbeat counts them per child, as values restarts/{service}/{instance}
        restarts = {k[len("restarts/"):]: v for (svc, _), (h, _) in twin.health.items() if svc == "launcher"
                    for k, v in h.values.items() if k.startswith("restarts/")}
        lines = ["| service | rx | tx | rejected | queue | restarts | age |", "|---|---|---|---|---|---|---|"]
        for (svc, inst), (h, seen) in sorted(twin.health.items()):
            age = now - seen
            flag = " ⚠" if age > stale_s else ""
            n = h.values.get("restarts", "") if svc == "launcher" else restarts.get(f"{svc}/{inst}", "")
            lines.append(f"| {svc}/{inst} | {h.received} | {h.published} | {h.rejected} | {h.queue_depth} | "
                         f"{n} | {age:.0f} s{flag} |")
        self._set(self.health_md, "\n".join(lines) if twin.health else "no heartbeats yet")

    @staticmethod
    def _set(handle: Any, content: str) -> None:
        if handle.content != content:  # unchanged text is not resent
            handle.content = content

    def clients(self) -> int:
        return len(self.server.get_clients())

    def close(self) -> None:
        self.server.stop()
