"""The page: a viser server whose scene and panel mirror the :class:`~aerotwin.viewer.twin.Twin`.

Scene tree (every parent exists before its children, as viser's client requires):

    /f_{fleet}                       one frame per fleet; hidden when another fleet is selected
    /f_{fleet}/t_{tile}              one frame per point tile, at the tile's corner; hidden under a mesh
    /f_{fleet}/t_inbox/i{k}          the newest points, one node per update (filed into tiles a few updates later)
                                     (k, and the chunks' k, are the lowest free: a name is reused once dropped)
    /f_{fleet}/t_{tile}/c{k}         one point-cloud node per chunk, points relative to the corner (float16 is
                                     then precise to 1.6 cm or better over a 20 m tile, half the bytes of float32)
    /f_{fleet}/m_{tile}              one mesh per mesh tile, replaced by each new version
    /f_{fleet}/d_{drone}             each drone: a marker (a sphere in its colour) with its name
    /f_{fleet}/tr_{drone}/p{k}       its trajectory in pieces of TRAJECTORY_PIECE segments: only the newest piece is
                                     re-sent as the drone flies, the older ones stay as they are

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

from .point_budget import INBOX, DropChunk, PutChunk
from .twin import PutMesh, TileVisibility, Twin

log = logging.getLogger(__name__)

MESH_COLOR = (176, 184, 196)  # a light concrete grey when a tile has no vertex colours
ALL_FLEETS = "all fleets"
TRAJECTORY_PIECE = 256
"""Segments per trajectory piece: a drone's line is re-sent in pieces this long, so a long flight costs the page one
small update per move instead of its whole history (4000 segments at 10 Hz would be ~1 MB/s per drone)."""
PANEL_PERIOD_S = 0.5
"""The panel's text is rebuilt at most this often: React re-renders the page's main thread for every change."""
DRONE_MARKER_M = 1.5
"""Radius of a drone's marker, m: a few pixels when the whole city is in view."""


def framing(lo: np.ndarray, hi: np.ndarray, fov: float = 75.0 * np.pi / 180.0, aspect: float = 1.6,
            direction: tuple = (-0.55, -0.65, 0.52)) -> tuple[tuple, tuple]:
    """(eye, look_at) of a camera that sees the whole box [lo, hi] from ``direction`` (towards the camera):
    the box's bounding sphere fits the narrower of the vertical field of view ``fov`` and the horizontal one,
    plus a tenth. look_at is the box's centre at its floor, so the ground of the city stays in view."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    centre = (lo + hi) / 2
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 5.0)
    half = min(fov, 2 * np.arctan(np.tan(fov / 2) * aspect)) / 2
    dist = 1.1 * radius / np.sin(half)
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    look = np.array([centre[0], centre[1], lo[2]])
    eye = centre + dist * d
    return tuple(float(x) for x in eye), tuple(float(x) for x in look)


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

    def __init__(self, host: str, port: int, point_size: float, footprint: tuple | None = None,
                 height_range: tuple = (0.0, 40.0)):
        import viser  # lazy: `aerotwin viewer --help` must not pay for it

        _cache_viser_prop_hints()

        self.server = viser.ViserServer(host=host, port=port, label="aerotwin — live twin", verbose=False)
        self.port = self.server.get_port() if hasattr(self.server, "get_port") else port
        self.point_size = point_size
        self.height_range = tuple(height_range)
        self.server.scene.set_up_direction("+z")
        # No image-based lighting: viser's default "warehouse" environment map is pre-filtered (PMREM) in the browser
        # the first time a lit material (a drone marker, a mesh tile) appears; in a software-rendered page (headless
        # chromium, SwiftShader) that stalls the page for 10-14 s, and every scan queued behind it waits. The
        # lights below shade meshes and markers instead (a sky/ground hemisphere and a low sun, no shadows).
        self.server.scene.configure_environment_map(hdri=None)
        self.server.scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(110, 110, 120),
                                               intensity=2.0)
        self.server.scene.add_light_directional("/lights/sun", intensity=1.5, wxyz=(0.88, 0.28, -0.36, 0.12))
        self._frames: dict[str, Any] = {}
        self._nodes: dict[str, Any] = {}
        self._pieces: dict[str, int] = {}  # trajectory node -> pieces sent
        # The camera frames the city's footprint from the first frame (before any point), then what was mapped.
        self._footprint = footprint
        self._framed: tuple[np.ndarray, np.ndarray] | None = None
        self._framed_extent = 0.0
        if footprint is not None:
            fp = np.asarray(footprint, float)
            self._aim(np.array([fp[0], fp[1], height_range[0]]), np.array([fp[2], fp[3], height_range[1]]), False)
        else:
            self.server.initial_camera.position = (-60.0, -60.0, 70.0)
            self.server.initial_camera.look_at = (30.0, 30.0, 0.0)
        self._panel_at = 0.0
        self._legend_key: tuple | None = None
        self._selected = ALL_FLEETS
        self._show_meshes = True
        self.pending: dict[str, Any] = {}  # control -> requested value, applied by the render timer
        self._pending_lock = threading.Lock()

        gui = self.server.gui
        self.bus_md = gui.add_markdown("**Bus:** starting …")
        self.fit_btn = gui.add_button("Fit the whole twin", hint="frame every point and drone in this view")
        self.fit_btn.on_click(lambda ev: self._ask("fit", getattr(ev, "client_id", None)))
        self.fleet_dd = gui.add_dropdown("Fleet", (ALL_FLEETS,), initial_value=ALL_FLEETS)
        self.color_dd = gui.add_dropdown("Colour points by", ("height", "drone"), initial_value="height")
        self.show_mesh_cb = gui.add_checkbox("Show mesh tiles", True)
        self.mesh_cb = gui.add_checkbox("Meshes replace points", True, hint="hide a tile's raw points under its mesh")
        self.stats_md = gui.add_markdown("")
        self.legend_md = gui.add_markdown("")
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
            if what == "fit":  # several views may ask at once
                self.pending.setdefault("fit", set()).add(value)
            else:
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
                    inbox = op.tile == INBOX  # its frame sits at the world origin, each node at its own
                    name = f"{self._tile_frame(fleet, op.tile, None if inbox else op.origin)}/{op.chunk}"
                    # world-sized points shrink with distance; a thinned tile (one point in 2^level) draws them
                    # 2^(level/2) larger, so its surface stays closed instead of turning into confetti
                    self._nodes[name] = self._shed_copy(self.server.scene.add_point_cloud(
                        name, op.points, op.colors, point_size=self.point_size * 2.0 ** (op.level / 2),
                        precision=op.precision, point_shape="square", point_shading="flat",
                        position=tuple(float(x) for x in op.origin) if inbox else (0.0, 0.0, 0.0)))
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

    @staticmethod
    def _shed_copy(node: Any) -> Any:
        """Drop the handle's own copy of a node's arrays. viser keeps two: the queued message's (what every browser
        is sent, and replayed to one that joins later) and the handle's (for its getters and to compare assignments
        against). This page never reads or re-assigns a point cloud's or mesh's arrays after creating it (a change
        is a new node), so the handle's copy only doubled the viewer's memory per point shown (9 B) and per mesh
        tile (~0.6 MB; issue 32). Left alone where viser's handles are not built this way."""
        props = getattr(getattr(node, "_impl", None), "props", None)
        for k, v in list(vars(props).items()) if props is not None else ():
            if isinstance(v, np.ndarray) and v.size > 0:
                object.__setattr__(props, k, np.empty((0, *v.shape[1:]), v.dtype))
        return node

    def _aim(self, lo: np.ndarray, hi: np.ndarray, clients: bool, only: set | None = None) -> None:
        """Point the initial camera (what a page opening later starts with) at the box, and with ``clients`` the
        views already open too (all of them, or the client ids in ``only``)."""
        eye, look = framing(lo, hi)
        self.server.initial_camera.look_at = look
        self.server.initial_camera.position = eye
        if clients:
            for cid, client in self.server.get_clients().items():
                if only is None or cid in only:
                    with client.atomic():
                        client.camera.look_at = look
                        client.camera.position = eye
        self._framed = (np.asarray(lo, float), np.asarray(hi, float))

    def _frame(self, twin: Twin, fit: set | None) -> None:
        """Frame the city's footprint and everything mapped: on request ("fit", for the views that asked); the
        initial camera (a page opening later) whenever the mapped box grew by a quarter, and the views already
        open only the first time something arrives (then their user steers)."""
        b = twin.bounds()
        if b is None:
            return
        lo, hi = b
        if self._footprint is not None:  # the city, and what was mapped within a margin of it (the ground a
            fp = np.asarray(self._footprint, float)  # long-range LiDAR sees far outside is not the city)
            m = 0.15 * (fp[2:] - fp[:2])
            lo = np.r_[np.minimum(np.maximum(lo[:2], fp[:2] - m), fp[:2]), lo[2]]
            hi = np.r_[np.maximum(np.minimum(hi[:2], fp[2:] + m), fp[2:]), hi[2]]
        extent = float(np.max(hi - lo))
        if fit:
            self._aim(lo, hi, True, only=None if None in fit else fit)
        if self._framed_extent and extent < 1.25 * self._framed_extent:
            return
        first = self._framed_extent == 0.0
        self._framed_extent = max(extent, 1.0)
        self._aim(lo, hi, first)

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
        self._nodes[name] = self._shed_copy(node)  # same name: viser replaces the previous version of this tile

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
    def render(self, twin: Twin, bus_ok: bool, bus_why: str, now: float, stale_s: float,
               fit: set | None = None) -> None:
        """Drones, trajectories and the panel, from the twin (the caller holds the twin's lock)."""
        self._frame(twin, fit)
        with self.server.atomic():
            for fname, f in twin.fleets.items():
                for drone, track in f.tracks.items():
                    if not track.updated:
                        continue
                    track.updated = False
                    base = self._fleet_frame(fname)
                    key = f"{base}/d_{drone}"
                    color = twin.drone_color(fname, drone)
                    pos = tuple(float(x) for x in track.position)
                    if key not in self._nodes:
                        self._nodes[key] = self.server.scene.add_icosphere(key, radius=DRONE_MARKER_M, color=color,
                                                                           position=pos)
                        self._nodes[key + "/name"] = self.server.scene.add_label(key + "/name", drone,
                                                                                 position=(0.0, 0.0, 2.5))
                    else:
                        self._nodes[key].position = pos
                    self._trajectory(f"{base}/tr_{drone}", track.segments(), color)
        if now - self._panel_at >= PANEL_PERIOD_S or not bus_ok:
            self._panel_at = now
            self._panel(twin, bus_ok, bus_why, now, stale_s)

    def _trajectory(self, name: str, seg: np.ndarray, color: tuple) -> None:
        """A trajectory as pieces of TRAJECTORY_PIECE segments: only the pieces at and after the last one sent are
        (re-)sent; older pieces stay as drawn (once the trajectory is at its length cap and sheds its oldest
        vertices, a piece's boundary may then be off by the few segments shed since; the line stays whole)."""
        if name not in self._frames:
            self._frames[name] = self.server.scene.add_frame(name, show_axes=False)
        pieces = max(1, -(-len(seg) // TRAJECTORY_PIECE))
        sent = self._pieces.get(name, 0)
        for k in range(pieces, sent):  # fewer pieces than before (a new, shorter trajectory)
            node = self._nodes.pop(f"{name}/p{k}", None)
            if node is not None:
                node.remove()
        for k in range(max(0, min(sent, pieces) - 1), pieces):
            part = seg[k * TRAJECTORY_PIECE:(k + 1) * TRAJECTORY_PIECE]
            if len(part):
                self._nodes[f"{name}/p{k}"] = self.server.scene.add_line_segments(
                    f"{name}/p{k}", part.astype(np.float32), color, thickness=2.0, thickness_units="screen")
        self._pieces[name] = pieces

    def _panel(self, twin: Twin, bus_ok: bool, bus_why: str, now: float, stale_s: float) -> None:
        if bus_ok:
            bus = f"**Bus:** connected — {bus_why}"
        else:
            bus = (f"<span style='color:#c00'>**BUS UNREACHABLE** — {bus_why}.</span> "
                   "The scene below is what arrived before; nothing new will appear until the bus is back.")
        self._set(self.bus_md, bus)
        s = twin.stats()
        cov = twin.coverage()
        self._set(self.stats_md,
                  f"Points shown **{s['points_shown']:,}** of {s['points_received']:,} received · "
                  f"tiles {s['tiles']} · chunks {s['chunks']} · mesh tiles **{s['mesh_tiles']}** · "
                  f"drones {s['drones']}"
                  + (f" · coverage **{100 * cov:.1f} %** of the city's ground footprint" if cov is not None else ""))
        self._legend(twin)
        lines = []
        for fname, f in sorted(twin.fleets.items()):
            rates = twin.drone_rates(fname, now)
            for drone, tr in sorted(f.tracks.items()):
                p = tr.position
                age = now - tr.seen
                ups, pps = rates.get(drone, (0.0, 0.0))
                lines.append(f"- {fname}/{drone}: ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m · "
                             f"{pps:,.0f} new points/s in {ups:.1f} updates/s"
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
        lines = ["| service | rx | tx | rejected | queue (oldest) | dropped | restarts | age |",
                 "|---|---|---|---|---|---|---|---|"]
        behind = []  # issue 32: a service that is behind is marked in its row and says why below the table
        for (svc, inst), (h, seen) in sorted(twin.health.items()):
            age = now - seen
            flag = " ⚠" if age > stale_s else ""
            n = h.values.get("restarts", "") if svc == "launcher" else restarts.get(f"{svc}/{inst}", "")
            why = twin.behind(h)
            if why:
                behind.append(f"- **{svc}/{inst} is behind**: {why}")
            lines.append(f"| {svc}/{inst}{' ⏳ behind' if why else ''} | {h.received} | {h.published} | "
                         f"{h.rejected} | {h.queue_depth} ({h.oldest_wait_s:.1f} s) | {h.dropped} | {n} | "
                         f"{age:.0f} s{flag} |")
        lines += [""] + behind if behind else []
        self._set(self.health_md, "\n".join(lines) if twin.health else "no heartbeats yet")

    def _legend(self, twin: Twin) -> None:
        """What the colours mean: the height ramp with its ends, or each drone's colour; the mesh grey."""
        from .colors import height_colors

        drones = tuple((f, d) for f, fl in sorted(twin.fleets.items()) for d in sorted(fl.drone_index))
        key = (twin.color_by, drones if twin.color_by == "drone" else ())
        if key == self._legend_key:
            return
        self._legend_key = key

        def swatch(rgb) -> str:
            return (f"<span style='display:inline-block;width:14px;height:10px;"
                    f"background:rgb({int(rgb[0])},{int(rgb[1])},{int(rgb[2])})'></span>")

        if twin.color_by == "height":
            lo, hi = self.height_range
            ramp = height_colors(np.linspace(lo, hi, 9), lo, hi)
            text = (f"**Colours:** height {lo:.0f} m " + "".join(swatch(c) for c in ramp) + f" {hi:.0f} m and above")
        else:
            text = "**Colours:** " + " · ".join(f"{swatch(twin.drone_color(f, d))} {d}" for f, d in drones)
        text += f" · {swatch(MESH_COLOR)} mesh tile · {swatch((0, 0, 0))} drone marker in its drone's colour"
        self._set(self.legend_md, text)

    @staticmethod
    def _set(handle: Any, content: str) -> None:
        if handle.content != content:  # unchanged text is not resent
            handle.content = content

    def mark(self) -> int | None:
        """Id of the newest message queued for the browsers (viser's buffer counter), for :meth:`delivered`."""
        try:
            return self.server._websock_server.get_message_buffer().message_counter - 1
        except AttributeError:  # another viser: no marks, see delivered()
            return None

    def delivered(self, mark: int | None) -> bool:
        """Has every connected browser's stream taken the messages up to ``mark`` (so removing a node now can no
        longer cancel its creation in viser's buffer, which culls a created-then-removed node unsent)? True with
        no browser or no mark."""
        if mark is None:
            return True
        try:
            cursors = self.server._websock_server.get_message_buffer().generator_cursors
            return all(c >= mark for c in list(cursors.values()))
        except AttributeError:
            return True

    def clients(self) -> int:
        return len(self.server.get_clients())

    def close(self) -> None:
        self.server.stop()
