"""The teleoperation message protocol, version 1: JSON text frames over one WebSocket (``/ws``).

Every message is a JSON object with ``"v": 1`` and a ``"type"``. Client to server (at most
:data:`MAX_MESSAGE_BYTES` each):

===================  ==========================================  ======================================
type                 fields                                      effect
===================  ==========================================  ======================================
``hello``            ``client`` (str, optional)                  nothing (the server has already sent
                                                                 its ``welcome``)
``joystick``         ``x``, ``y``: numbers, ``x^2 + y^2 <= 1``   the operator's set-point
                                                                 ``xi_dot* = max_speed (x, y)`` [m/s],
                                                                 world frame, held until the next one
``pause``            ``paused``: bool                            stop / resume the control loop
``reset``            (none)                                      back to the initial configuration,
                                                                 at rest; stops a recording
``add_obstacle``     ``x``, ``y``: numbers [m], ``|x|, |y| <=``  a point obstacle in a free slot
                     :data:`WORLD_LIMIT`
``remove_obstacle``  ``x``, ``y`` [m], or ``index`` (int)        the obstacle nearest (x, y) within
                                                                 :data:`PICK_RADIUS`, or slot ``index``
``record``           ``action``: ``"start"`` or ``"stop"``       start: the robot is put at rest where
                                                                 it stands and every control step's
                                                                 set-point is kept; stop: the
                                                                 recording is written as a scenario file
===================  ==========================================  ======================================

Obstacles cannot be changed while recording (a scenario file holds one obstacle field).

Server to client: ``welcome`` (once: ``session``, ``tier``, ``dt``, ``max_speed``, ``robot``,
``obstacle_influence``, ``max_obstacles``, ``constraints``, ``limits``); ``state`` (every
``state_every`` control steps: ``step``, ``t``, ``q``, ``xi``, ``xi_ref``, ``xi_dot_cmd``,
``xi_dot_f``, ``u``, ``speed_cmd``, ``speed_filtered``, ``alpha``, ``beta``, ``active``,
``active_index``, ``potential``, ``clearance``, ``obstacles``, ``paused``, ``recording``,
``recorded_steps``, ``missed_deadlines`` (late steps and skipped periods), ``lost_periods`` (the
periods skipped after a stall), ``dropped_frames`` (this connection's frames beyond the rate),
``step_s``, ``step_p99_s``, ``period_s``); ``recording``
(a recording started); ``recorded`` (``path``, ``steps``); ``error`` (``error``: what was wrong,
``request``: the message type if known). A message that fails validation is answered with an
``error`` and dropped: nothing of it reaches the controller. A server with every session slot
taken sends an ``error`` and closes the socket with code 1013 (try again later). Frames beyond
the server's rate (``--max-frames-per-s``) are dropped unread (one ``error`` says so), and a
connection that keeps flooding is closed with code 1008.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

VERSION = 1
#: Largest client message accepted [bytes]; larger ones are refused.
MAX_MESSAGE_BYTES = 1024
#: Largest ``|x|``, ``|y|`` of an obstacle [m].
WORLD_LIMIT = 100.0
#: How close [m] a ``remove_obstacle`` click must be to an obstacle.
PICK_RADIUS = 0.5
TYPES = ("hello", "joystick", "pause", "reset", "add_obstacle", "remove_obstacle", "record")


class ProtocolError(ValueError):
    """A client message that is not valid protocol; the text says what was wrong."""

    def __init__(self, message: str, request: str | None = None):
        super().__init__(message)
        self.request = request


@dataclass(frozen=True)
class Message:
    """A validated client message."""

    type: str
    fields: dict[str, Any]


def _reject_constant(name: str):
    raise ProtocolError(f"{name} is not a number this protocol accepts (NaN and infinities are refused)")


def _number(msg: dict, key: str, kind: str, limit: float | None = None) -> float:
    if key not in msg:
        raise ProtocolError(f"{kind}: missing field '{key}'", kind)
    value = msg[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{kind}: '{key}' = {json.dumps(value)[:40]}: expected a number", kind)
    value = float(value) if abs(value) < 1e300 else math.inf
    if not math.isfinite(value):
        raise ProtocolError(f"{kind}: '{key}' is not finite", kind)
    if limit is not None and abs(value) > limit:
        raise ProtocolError(f"{kind}: '{key}' = {value:.6g}: expected |{key}| <= {limit:g}", kind)
    return value


def parse(data: str | bytes) -> Message:
    """Validate one client frame and return it as a :class:`Message`.

    Raises:
      ProtocolError: naming what is wrong (size, JSON, version, type, field, value).
    """
    if isinstance(data, bytes):
        raise ProtocolError("binary frames are not part of the protocol: send JSON text")
    size = len(data.encode("utf-8", "surrogatepass"))
    if size > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {size} bytes: the limit is {MAX_MESSAGE_BYTES}")
    try:
        msg = json.loads(data, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        raise ProtocolError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"expected a JSON object, got {type(msg).__name__}")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in TYPES:
        raise ProtocolError(f"type = {json.dumps(kind)[:40]}: expected one of {list(TYPES)}")
    if msg.get("v") != VERSION:
        raise ProtocolError(f"{kind}: protocol version v = {json.dumps(msg.get('v'))[:20]}: expected {VERSION}", kind)
    if kind == "joystick":
        x = _number(msg, "x", kind, 1.0)
        y = _number(msg, "y", kind, 1.0)
        if x * x + y * y > 1.0 + 1e-6:
            raise ProtocolError(f"joystick: (x, y) = ({x:.4g}, {y:.4g}) is outside the unit disc", kind)
        return Message(kind, {"x": x, "y": y})
    if kind == "pause":
        paused = msg.get("paused")
        if not isinstance(paused, bool):
            raise ProtocolError(f"pause: 'paused' = {json.dumps(paused)[:20]}: expected true or false", kind)
        return Message(kind, {"paused": paused})
    if kind == "add_obstacle":
        return Message(kind, {"x": _number(msg, "x", kind, WORLD_LIMIT), "y": _number(msg, "y", kind, WORLD_LIMIT)})
    if kind == "remove_obstacle":
        if "index" in msg:
            index = msg["index"]
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < 10_000:
                shown = json.dumps(index)[:20]
                raise ProtocolError(f"remove_obstacle: 'index' = {shown}: expected a slot number", kind)
            return Message(kind, {"index": index})
        return Message(kind, {"x": _number(msg, "x", kind, WORLD_LIMIT), "y": _number(msg, "y", kind, WORLD_LIMIT)})
    if kind == "record":
        action = msg.get("action")
        if action not in ("start", "stop"):
            raise ProtocolError(f"record: 'action' = {json.dumps(action)[:20]}: expected 'start' or 'stop'", kind)
        return Message(kind, {"action": action})
    if kind == "hello":
        client = msg.get("client", "")
        if not isinstance(client, str):
            raise ProtocolError("hello: 'client' must be a string", kind)
        return Message(kind, {"client": client[:80]})
    return Message(kind, {})  # reset


def encode(kind: str, **fields: Any) -> str:
    """A server message as JSON text (``v`` and ``type`` first)."""
    return json.dumps({"v": VERSION, "type": kind, **fields}, separators=(",", ":"), allow_nan=False)
