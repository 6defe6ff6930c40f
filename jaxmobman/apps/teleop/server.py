"""The teleoperation server: one page, one WebSocket per browser tab, one live robot per socket.

``jaxmobman teleop`` builds a :class:`TeleopServer` and runs it with aiohttp. Each connection gets
its own :class:`~jaxmobman.apps.teleop.session.LiveSession` (up to ``max_sessions``; beyond, a clear
refusal) stepped by its own control task at the control period, against absolute deadlines:

- a step that ends after its deadline counts as a **missed deadline** (reported in every state
  message); the simulation still advances exactly one step per period of simulated time, and the
  loop skips whole periods if it falls more than ``resync_periods`` behind, each skipped period
  counted as a missed deadline too (and in ``lost_periods``): time the loop lost is never hidden;
- each socket's frames are read fairly (:mod:`jaxmobman.apps.teleop.rate_limit`): a yield after every
  frame, and frames beyond ``max_frames_per_s`` are dropped unparsed and counted
  (``dropped_frames`` in the state messages and in ``/health``), so one flooding client cannot
  take the other sessions' control time; a connection that has dropped ten bursts' worth is a
  flood, not a burst, and is closed (code 1008), freeing its slot;
- states go to the page every ``state_every`` steps (50 Hz at the default 100 Hz control);
- every client message is validated by :func:`jaxmobman.apps.teleop.protocol.parse` before anything of
  it reaches the session; a bad one is answered with an ``error`` and dropped;
- a closed socket cancels its task and frees its session slot.

The page and its script are files of this package (``teleop/static``): nothing is downloaded.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import hmac
import itertools
import secrets
import time
from importlib import resources
from pathlib import Path

import numpy as np

from jaxmobman.apps.teleop import protocol
from jaxmobman.apps.teleop.origin import SECURITY_HEADERS, OriginPolicy
from jaxmobman.apps.teleop.rate_limit import FrameBudget
from jaxmobman.apps.teleop.session import MAX_OBSTACLES, LiveSession, write_recording

_STATIC = {"app.js": "application/javascript", "style.css": "text/css", "index.html": "text/html"}


class TeleopServer:
    """The aiohttp application of ``jaxmobman teleop``.

    Args:
      plant: the plant every session steps (``KinematicPlant()``, ``MJXPlant(robot)``, ...).
      tier: its name, for the page.
      scenario: initial configuration and obstacles of every session (paper mission when None).
      robot, gains: defaults when None.
      record_dir: where recordings are written (``session-<run>-<id>-<n>.npz``, ``<run>`` this
        server's run id: a restarted server never overwrites an earlier one's files).
      max_recordings, max_record_bytes: how many recordings, and how many bytes of them, this
        server writes at most; beyond, ``record start`` gets an ``error`` saying so.
      max_sessions: simultaneous robots; one more connection is refused.
      state_every: control steps between state messages.
      origin_policy: which ``Host`` and ``Origin`` headers are accepted
        (:class:`~jaxmobman.apps.teleop.origin.OriginPolicy`; default: loopback names and the page's own
        origin only).
      max_frames_per_s, frame_burst: each connection's frame budget
        (:class:`~jaxmobman.apps.teleop.rate_limit.FrameBudget`); frames beyond it are dropped, and a
        connection that has dropped ``10 * frame_burst`` of them is closed with code 1008.
    """

    def __init__(
        self,
        plant,
        tier: str = "kinematic",
        scenario=None,
        robot=None,
        gains=None,
        record_dir: str | Path = "runs/teleop",
        max_sessions: int = 4,
        state_every: int = 2,
        resync_periods: int = 10,
        origin_policy: OriginPolicy | None = None,
        log=print,
        controller=None,
        max_recordings: int = 100,
        max_record_bytes: int = 1 << 30,
        token: str | None = None,
        max_frames_per_s: float = 100.0,
        frame_burst: int = 50,
    ):
        FrameBudget(max_frames_per_s, frame_burst, 0.0)  # validates both
        if not (isinstance(max_sessions, int) and max_sessions >= 1):
            raise ValueError(f"max_sessions = {max_sessions!r}: expected an integer >= 1")
        if not (isinstance(state_every, int) and state_every >= 1):
            raise ValueError(f"state_every = {state_every!r}: expected an integer >= 1")
        self.plant, self.tier, self.scenario = plant, tier, scenario
        self.robot, self.gains = robot, gains
        self.record_dir = Path(record_dir)
        self.max_sessions = max_sessions
        self.state_every = state_every
        self.resync_periods = resync_periods
        self.origin_policy = OriginPolicy() if origin_policy is None else origin_policy
        self.controller = controller
        for name, value in (("max_recordings", max_recordings), ("max_record_bytes", max_record_bytes)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} = {value!r}: expected an integer >= 1")
        self.max_recordings, self.max_record_bytes = max_recordings, max_record_bytes
        self.run_id = time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(3)
        self.recorded_count, self.recorded_bytes = 0, 0
        if token is not None and not (isinstance(token, str) and len(token) >= 16):
            raise ValueError("token: expected a string of at least 16 characters (or None for no token)")
        self.token = token
        self.refused_token = 0
        self.refused_origin = 0
        self.log = log
        self.sessions: dict[int, LiveSession] = {}
        self.missed: dict[int, int] = {}
        self.periods: dict[int, collections.deque] = {}
        self._ids = itertools.count(1)
        self._recordings = itertools.count(1)
        self.recording_now: set[int] = set()  # sessions recording now (they count against the limit)
        self.refused = 0
        self.max_frames_per_s, self.frame_burst = max_frames_per_s, frame_burst
        self.flood_drops = 10 * frame_burst  # dropped frames after which a connection is closed
        self.closed_floods = 0
        self.budgets: dict[int, FrameBudget] = {}
        self.lost: dict[int, int] = {}
        self.dropped_frames = 0  # over every connection, closed ones included
        self.admitted_frames = 0  # likewise, the frames read and handled

    def new_session(self) -> LiveSession:
        return LiveSession(self.plant, self.scenario, self.robot, self.gains, controller=self.controller)

    def warm_up(self) -> float:
        """Compile the live step before the first connection; returns seconds."""
        return self.new_session().warm_up()

    def app(self):
        from aiohttp import web

        @web.middleware
        async def guard(request, handler):
            # Before any handler runs: a refused handshake never becomes a WebSocket.
            sockname = request.transport.get_extra_info("sockname") if request.transport is not None else None
            local = sockname[0] if isinstance(sockname, tuple) and sockname else None
            reason = self.origin_policy.refusal(request.headers.get("Host"), request.headers.get("Origin"), local)
            if reason is not None:
                self.refused_origin += 1
                return web.Response(status=403, text=f"refused: {reason}\n", headers=SECURITY_HEADERS)
            given_in_url = False
            if self.token is not None:
                given = request.query.get("token")
                given_in_url = given is not None and hmac.compare_digest(given, self.token)
                cookie = request.cookies.get(TOKEN_COOKIE)
                if not (given_in_url or (cookie is not None and hmac.compare_digest(cookie, self.token))):
                    self.refused_token += 1
                    text = "refused: this server needs its token (open the URL it printed at start-up)\n"
                    return web.Response(status=403, text=text, headers=SECURITY_HEADERS)
            try:
                response = await handler(request)
            except web.HTTPException as exc:
                exc.headers.update(SECURITY_HEADERS)
                raise
            if not response.prepared:  # a WebSocket's headers went out with the handshake
                response.headers.update(SECURITY_HEADERS)
                if given_in_url:  # the page's own requests (assets, socket) carry it from now on
                    response.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict", path="/")
            return response

        # aiohttp's own replies to malformed requests never reach this middleware: the runner's
        # connection handler adds the headers to them (_protected_runner).
        app = web.Application(middlewares=[guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/health", self._health)
        return app

    async def _index(self, request):
        return self._file("index.html")

    async def _static(self, request):
        name = request.match_info["name"]
        if name not in _STATIC:
            from aiohttp import web

            raise web.HTTPNotFound(text=f"no such file: {name}")
        return self._file(name)

    def _file(self, name: str):
        from aiohttp import web

        body = resources.files("jaxmobman.apps.teleop").joinpath("static", name).read_bytes()
        return web.Response(body=body, content_type=_STATIC[name], headers={"Cache-Control": "no-store"})

    async def _health(self, request):
        from aiohttp import web

        return web.json_response(
            {
                "protocol": protocol.VERSION,
                "tier": self.tier,
                "sessions": len(self.sessions),
                "max_sessions": self.max_sessions,
                "refused": self.refused,
                "refused_origin": self.refused_origin,
                "refused_token": self.refused_token,
                "dropped_frames": self.dropped_frames,
                "admitted_frames": self.admitted_frames,
                "closed_floods": self.closed_floods,
            }
        )

    async def _websocket(self, request):
        from aiohttp import WSMsgType, web

        # Frames a little over the protocol's limit still arrive, to be answered with an error;
        # far larger ones close the socket (aiohttp, code 1009).
        ws = web.WebSocketResponse(max_msg_size=64 * protocol.MAX_MESSAGE_BYTES, heartbeat=20.0)
        await ws.prepare(request)
        if len(self.sessions) >= self.max_sessions:
            self.refused += 1
            await ws.send_str(
                protocol.encode(
                    "error", error=f"server full: {self.max_sessions} sessions are running; try again later"
                )
            )
            await ws.close(code=1013, message=b"server full")
            return ws
        sid = next(self._ids)
        session = self.new_session()
        self.sessions[sid] = session
        self.missed[sid] = 0
        self.lost[sid] = 0
        self.periods[sid] = collections.deque(maxlen=100)
        loop = asyncio.get_running_loop()
        budget = self.budgets[sid] = FrameBudget(self.max_frames_per_s, self.frame_burst, loop.time())
        control = {"paused": False}
        await ws.send_str(self._welcome(sid, session))
        task = asyncio.create_task(self._control_loop(sid, session, ws, control))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:
                    break
                if msg.type not in (WSMsgType.TEXT, WSMsgType.BINARY):
                    continue
                if not budget.admit(loop.time()):
                    self.dropped_frames += 1
                    limit = f"{self.max_frames_per_s:g} per second"
                    if budget.dropped == 1:  # said once; the count goes on in every state message
                        await self._reply_error(ws, f"rate limit: frames beyond {limit} are dropped (dropped_frames)")
                    if budget.dropped > self.flood_drops:  # a flood, not a burst: free the slot
                        self.closed_floods += 1
                        await self._reply_error(ws, f"closed: {budget.dropped} frames beyond {limit} (a flood)")
                        await ws.close(code=1008, message=b"frame flood")
                        break
                    # Read this socket again only once a frame would be admitted: the rest of a
                    # flood waits in the client's own buffers.
                    await asyncio.sleep(budget.wait(loop.time()))
                    continue
                self.admitted_frames += 1
                if msg.type == WSMsgType.TEXT:
                    await self._handle(sid, session, ws, control, msg.data)
                else:
                    await self._reply_error(ws, protocol.ProtocolError("binary frames are not part of the protocol"))
                await asyncio.sleep(0)  # buffered frames come without a yield: let the other sessions run
        finally:
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
            self.sessions.pop(sid, None)
            self.recording_now.discard(sid)
            self.missed.pop(sid, None)
            self.lost.pop(sid, None)
            self.budgets.pop(sid, None)
            self.periods.pop(sid, None)
        return ws

    def _welcome(self, sid: int, session: LiveSession) -> str:
        robot = session.robot
        return protocol.encode(
            "welcome",
            session=sid,
            tier=self.tier,
            dt=session.dt,
            max_speed=session.max_speed,
            robot={k: np.asarray(v).tolist() for k, v in robot.to_dict().items()},
            obstacle_influence=float(session.gains.obstacle_influence),
            max_obstacles=MAX_OBSTACLES,
            constraints=list(session.constraint_names),
            state_every=self.state_every,
            limits={"max_message_bytes": protocol.MAX_MESSAGE_BYTES, "world_limit_m": protocol.WORLD_LIMIT},
        )

    async def _reply_error(self, ws, exc: protocol.ProtocolError | str, request: str | None = None) -> None:
        text = str(exc)
        request = getattr(exc, "request", None) or request
        if not ws.closed:
            try:
                await ws.send_str(protocol.encode("error", error=text, request=request))
            except ConnectionError:  # the client went away meanwhile: nothing to tell
                pass

    async def _handle(self, sid: int, session: LiveSession, ws, control: dict, data: str) -> None:
        try:
            msg = protocol.parse(data)
        except protocol.ProtocolError as exc:
            await self._reply_error(ws, exc)
            return
        f = msg.fields
        error = None
        if msg.type == "joystick":
            session.set_joystick(f["x"], f["y"])
        elif msg.type == "pause":
            control["paused"] = f["paused"]
        elif msg.type == "reset":
            if session.recording is not None:  # a reset ends the recording: it is saved, not lost
                error = await self._stop_recording(sid, session, ws)
            session.reset()
            self.missed[sid] = self.lost[sid] = 0
        elif msg.type == "add_obstacle":
            error = session.add_obstacle(f["x"], f["y"])
        elif msg.type == "remove_obstacle":
            error = session.remove_obstacle(f.get("x"), f.get("y"), f.get("index"))
        elif msg.type == "record":
            if f["action"] == "start":
                error = self._recording_limit() or session.start_recording()
                if error is None:
                    self.recording_now.add(sid)
                    await ws.send_str(protocol.encode("recording"))
            else:
                error = await self._stop_recording(sid, session, ws)
        if error is not None:
            await self._reply_error(ws, error, msg.type)

    def _recording_limit(self) -> str | None:
        # Recordings in progress count: sessions starting at once may not pass the limit together.
        if self.recorded_count + len(self.recording_now) >= self.max_recordings:
            going = f", {len(self.recording_now)} of them in progress" if self.recording_now else ""
            return f"record: this server has its {self.max_recordings} recordings{going} (--max-recordings)"
        if self.recorded_bytes >= self.max_record_bytes:
            mb = self.max_record_bytes / 2**20
            return f"record: this server has written {mb:.0f} MB of recordings, its limit (--max-record-mb)"
        return None

    def recording_path(self, sid: int) -> Path:
        """A new file in the record folder, named with this server's run id; never an existing one."""
        while True:
            path = self.record_dir / f"session-{self.run_id}-{sid}-{next(self._recordings)}.npz"
            if not path.exists():
                return path

    async def _stop_recording(self, sid: int, session: LiveSession, ws) -> str | None:
        """End the session's recording and write it off the event loop (a thread): the control loops
        of every session go on meanwhile. The ``recorded`` message names the file relative to the
        record folder."""
        rec, error = session.detach_recording()
        self.recording_now.discard(sid)
        if error is not None:
            return error
        self.record_dir.mkdir(parents=True, exist_ok=True)
        path = self.recording_path(sid)
        try:
            saved, steps = await asyncio.to_thread(write_recording, rec, path, session.dt)
        except OSError as exc:
            return f"record: could not write {path.name} ({exc.strerror or exc})"
        self.recorded_count += 1
        self.recorded_bytes += saved.stat().st_size
        name = str(saved.relative_to(self.record_dir))
        self.log(f"teleop: session {sid} recorded {steps} steps to {saved}")
        await ws.send_str(protocol.encode("recorded", path=name, steps=steps))
        return None

    async def _control_loop(self, sid: int, session: LiveSession, ws, control: dict) -> None:
        loop = asyncio.get_running_loop()
        dt = session.dt
        deadline = loop.time()
        last_start = None
        while not ws.closed:
            deadline += dt
            start = loop.time()
            if last_start is not None:
                self.periods[sid].append(start - last_start)
            last_start = start
            if not control["paused"]:
                session.step()
                if session.recording is not None and session.recording.get("full"):
                    error = await self._stop_recording(sid, session, ws)
                    await self._reply_error(ws, error or "record: the longest recording is reached; saved", "record")
            if session.step_count % self.state_every == 0 or control["paused"]:
                state = session.state()
                periods = self.periods[sid]
                state.update(
                    paused=control["paused"],
                    missed_deadlines=self.missed[sid],
                    lost_periods=self.lost[sid],
                    dropped_frames=self.budgets[sid].dropped,
                    period_s=float(np.mean(periods)) if periods else dt,
                )
                try:
                    await ws.send_str(protocol.encode("state", **state))
                except (ConnectionError, RuntimeError):
                    return
            now = loop.time()
            if now > deadline:
                self.missed[sid] += 1
                late = now - deadline
                if late > self.resync_periods * dt:
                    # Far behind (a stall): skip the whole periods lost, each one a missed deadline.
                    lost = int(late / dt)
                    self.missed[sid] += lost
                    self.lost[sid] += lost
                    deadline += lost * dt
                await asyncio.sleep(0)
            else:
                await asyncio.sleep(deadline - now)


#: The cookie that carries the start-up token once the page was opened with ``?token=``.
TOKEN_COOKIE = "jaxmobman_token"


#: Seconds a connection may take to send a whole request's headers, and may then stay idle
#: between requests, before it is closed (aiohttp's keep-alive timer runs from the connection's
#: start and is not moved by partial data, so it bounds both).
HEADER_TIMEOUT_S = 10.0


def urls(server: TeleopServer, host: str, port: int) -> list[str]:
    """The addresses to open the page at: the host given, or, listening on every address, the
    loopback one and this machine's own addresses (each with the token when there is one)."""
    from jaxmobman.apps.teleop.origin import WILDCARD_HOSTS, machine_addresses

    query = "" if server.token is None else f"?token={server.token}"
    hosts = ["127.0.0.1", *machine_addresses()] if host in WILDCARD_HOSTS else [host]
    return [f"http://{f'[{h}]' if ':' in h else h}:{port}/{query}" for h in hosts]


@functools.cache
def _protected_runner() -> type:
    """An ``aiohttp.web.AppRunner`` whose connections add :data:`SECURITY_HEADERS` to aiohttp's
    own replies too (a 400 for a malformed request is made by the connection's handler, before
    any middleware or signal of the application sees the request)."""
    from aiohttp import web, web_protocol, web_server

    class ProtectedHandler(web_protocol.RequestHandler):
        __slots__ = ()

        def handle_error(self, request, status=500, exc=None, message=None):
            response = super().handle_error(request, status, exc, message)
            response.headers.update(SECURITY_HEADERS)
            return response

    class ProtectedServer(web_server.Server):
        def __call__(self):
            return ProtectedHandler(self, loop=self._loop, **self._kwargs)

    class ProtectedRunner(web.AppRunner):
        async def _make_server(self):
            made = await super()._make_server()
            made.__class__ = ProtectedServer  # the same server, whose connections are ProtectedHandlers
            return made

    return ProtectedRunner


async def start(
    server: TeleopServer, host: str = "127.0.0.1", port: int = 8765, header_timeout: float = HEADER_TIMEOUT_S
):
    """Start serving ``server`` on ``host:port`` (``port`` 0: any free one); returns ``(runner,
    port)``, the port the socket got. ``await runner.cleanup()`` stops it."""
    from aiohttp import web

    runner = _protected_runner()(server.app(), access_log=None, keepalive_timeout=header_timeout, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, host or None, port)
    try:
        await site.start()
    except BaseException:
        await runner.cleanup()
        raise
    bound = runner.addresses[0][1] if runner.addresses else port
    return runner, bound


def serve(server: TeleopServer, host: str = "127.0.0.1", port: int = 8765, log=print) -> None:
    """Run ``server`` until interrupted (Ctrl-C). Its origin policy should name ``host``
    (``OriginPolicy(host, ...)``) when that is not a loopback address. Prints the URLs to open,
    with the port the socket got (``port`` 0 takes a free one)."""
    import sys

    # The control loop shares the interpreter with aiohttp (and, on the C MuJoCo tier, with the
    # physics callback): switch threads more often than the 5 ms default, so a step is never
    # held that long behind another thread.
    sys.setswitchinterval(0.0005)
    t0 = time.perf_counter()
    seconds = server.warm_up()
    log(f"teleop: live step compiled in {seconds:.1f} s ({time.perf_counter() - t0:.1f} s with set-up)")

    async def run() -> None:
        runner, bound = await start(server, host, port)
        try:
            sessions = f"up to {server.max_sessions} sessions"
            for i, url in enumerate(urls(server, host, bound)):
                lead = "teleop: open" if i == 0 else "            or"
                tail = f" (tier {server.tier}, {sessions}, Ctrl-C stops)" if i == 0 else ""
                log(f"{lead} {url}{tail}")
            await asyncio.Event().wait()
        finally:
            await runner.cleanup()

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        log("teleop: stopped")
