"""Virtual teleoperation: drive one simulated robot live from a browser joystick (``jaxmobman teleop``).

- :mod:`jaxmobman.apps.teleop.protocol`: the versioned JSON message protocol and its validation;
- :mod:`jaxmobman.apps.teleop.session`: one live robot (the rollout's step, once per control period),
  obstacle editing and recording to a scenario file;
- :mod:`jaxmobman.apps.teleop.server`: the aiohttp server (page, WebSocket, control loop per session);
- ``static/``: the page (HTML, CSS, JavaScript; no external downloads).
"""
