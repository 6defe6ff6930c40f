"""A teleoperation server on a loopback port, in a thread with its own event loop (for the tests)."""

import asyncio
import socket
import threading

from jaxmobman.apps.teleop.server import TeleopServer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RunningApp:
    """An aiohttp application on a loopback port, in a thread with its own event loop."""

    def __init__(self, app):
        self.make_app = lambda: app
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        from aiohttp import web

        self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        self.runner = web.AppRunner(self.make_app())
        self.loop.run_until_complete(self.runner.setup())
        site = web.TCPSite(self.runner, "127.0.0.1", self.port)
        self.loop.run_until_complete(site.start())
        self._ready.set()
        self.loop.run_forever()

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(30)
        return self

    def __exit__(self, *exc):
        asyncio.run_coroutine_threadsafe(self.runner.cleanup(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(30)
        self.loop.close()


class RunningServer(RunningApp):
    """A TeleopServer on a loopback port, in a thread with its own event loop."""

    def __init__(self, server: TeleopServer):
        super().__init__(None)
        self.server = server
        self.make_app = server.app

    def __enter__(self):
        self.server.warm_up()
        return super().__enter__()


class StartedServer(RunningServer):
    """A TeleopServer started as ``jaxmobman teleop`` starts it (:func:`jaxmobman.apps.teleop.server.start`:
    its timeouts, any host, port 0 for a free one), in a thread with its own event loop."""

    def __init__(self, server: TeleopServer, host: str = "127.0.0.1", port: int = 0, **options):
        super().__init__(server)
        self.host, self.port, self.options = host, port, options

    def _run(self):
        from jaxmobman.apps.teleop.server import start

        self.loop = asyncio.new_event_loop()
        asyncio.set_event_loop(self.loop)
        self.runner, self.port = self.loop.run_until_complete(start(self.server, self.host, self.port, **self.options))
        self.url = f"http://127.0.0.1:{self.port}"
        self._ready.set()
        self.loop.run_forever()
