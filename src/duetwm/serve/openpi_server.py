"""The openpi websocket protocol (as the PyPI ``openpi-client`` and RoboArena's evaluator speak it).

Per connection:

1. the client opens a websocket (optionally with ``Authorization: Api-Key KEY``); a wrong key gets
   a policy-violation close (1008) before anything else is sent;
2. the server sends its metadata as one msgpack frame (:meth:`Policy.metadata`);
3. each request is one binary msgpack(-numpy) frame; ``endpoint`` absent or ``"infer"`` = an
   inference (DROID keys, below), ``"reset"`` = a new episode, optionally with a new goal
   (``goal/side_image``, ``goal/wrist_image`` uint8 images; ``goal/state`` for privileged-state
   models); the reply is one binary msgpack frame (``{"actions": [N, 8], ...}`` or the reset status);
4. ``GET /healthz`` (plain HTTP, no websocket, no API key) answers 200 ``ok`` while the server runs;
5. a malformed request gets one text frame ``"error: <reason>"`` and the connection is closed
   (1007 invalid data, 1009 too big, 1011 internal error); other connections are unaffected.

Inference keys (DROID): ``observation/exterior_image_1_left`` (or ``ServeConfig.side_key``),
``observation/wrist_image_left``, ``observation/joint_position [7]``, ``observation/gripper_position [1]``,
``observation/cartesian_position [6]``; other keys (``prompt``, ``session_id``, ...) are ignored.

Requests carry only arrays and numbers: nothing in a request names a file, a module or a class, so
no request can make the server load or run anything it was not started with. Planning runs in a
bounded thread pool off the event loop, one :class:`PolicySession` per connection.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from duetwm.errors import DuetError, require

websockets = require("websockets", "serve", "duet serve")
from websockets.asyncio.server import ServerConnection, serve  # noqa: E402  (after the extra check)
from websockets.frames import CloseCode  # noqa: E402
from websockets.http11 import Request, Response  # noqa: E402

from duetwm.serve import codec
from duetwm.serve.policy import TIMING_KEYS, Goal, Observation, Policy, RequestError, image_from, vector_from

log = logging.getLogger("duetwm.serve")

JOINT_KEY = "observation/joint_position"
GRIPPER_KEY = "observation/gripper_position"
CARTESIAN_KEY = "observation/cartesian_position"
GOAL_KEYS = {"side": "goal/side_image", "wrist": "goal/wrist_image"}
GOAL_STATE_KEY = "goal/state"
MAX_KEYS = 64
HEALTH_PATH = "/healthz"


def parse_request(req: Any, policy: Policy) -> tuple[str, Observation | Goal | None]:
    """A decoded request -> (endpoint, payload); raises :class:`RequestError` naming the bad key."""
    if not isinstance(req, dict):
        raise RequestError(f"a request must be a msgpack map, got {type(req).__name__}")
    if len(req) > MAX_KEYS:
        raise RequestError(f"a request may have at most {MAX_KEYS} keys, got {len(req)}")
    if not all(isinstance(k, str) for k in req):
        raise RequestError("request keys must be strings")
    endpoint = req.get("endpoint", "infer")
    if endpoint not in ("infer", "reset"):
        raise RequestError(f"unknown endpoint {endpoint!r} (known: 'infer', 'reset')")
    cfg = policy.cfg
    if endpoint == "reset":
        present = [v for v, k in GOAL_KEYS.items() if k in req]
        if not present and GOAL_STATE_KEY not in req:
            return "reset", None
        for k in req:
            if k.startswith("goal/") and k not in (*GOAL_KEYS.values(), GOAL_STATE_KEY):
                raise RequestError(
                    f"unknown goal key '{k}' (known: {[*GOAL_KEYS.values(), GOAL_STATE_KEY]}); "
                    "goals are sent as images, never as paths"
                )
        missing = [GOAL_KEYS[v] for v in policy.views if v not in present and not policy.privileged]
        if missing:
            raise RequestError(f"reset with a goal needs {missing}")
        images = {v: np.array(image_from(GOAL_KEYS[v], req[GOAL_KEYS[v]], cfg)) for v in present}
        state = vector_from(GOAL_STATE_KEY, req[GOAL_STATE_KEY], 7) if GOAL_STATE_KEY in req else None
        return "reset", Goal(images, state)
    keys = {"side": cfg.side_key, "wrist": cfg.wrist_key}
    images = {}
    for v in policy.views:
        if keys[v] not in req:
            raise RequestError(f"missing key '{keys[v]}' ({v} camera image, uint8 [H, W, 3])")
        images[v] = image_from(keys[v], req[keys[v]], cfg)
    joints = vector_from(JOINT_KEY, req[JOINT_KEY], 7) if JOINT_KEY in req else None
    if GRIPPER_KEY not in req:
        raise RequestError(f"missing key '{GRIPPER_KEY}' (gripper position [1], 0 = open, 1 = closed)")
    gripper = float(vector_from(GRIPPER_KEY, req[GRIPPER_KEY], 1)[0])
    pose = vector_from(CARTESIAN_KEY, req[CARTESIAN_KEY], 6) if CARTESIAN_KEY in req else None
    if joints is None and cfg.action_space != "eef":
        raise RequestError(f"missing key '{JOINT_KEY}' (joint positions [7], needed for joint actions)")
    if joints is None and pose is None:
        raise RequestError(f"missing key '{CARTESIAN_KEY}' (end-effector pose [6]) or '{JOINT_KEY}'")
    return "infer", Observation(images, joints, gripper, pose)


class OpenPIServer:
    """Serves a :class:`Policy` over the openpi websocket protocol (see the module docstring).

    Args:
        policy: the shared policy.
        host: interface to bind (``127.0.0.1`` by default: expose it deliberately).
        port: TCP port (0 = an ephemeral one; read :attr:`port` after start).
        api_key: if set, clients must send ``Authorization: Api-Key <api_key>``.
    """

    def __init__(self, policy: Policy, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None):
        self.policy = policy
        self.cfg = policy.cfg
        self.host = host
        self.port = port
        self.api_key = api_key
        self.pool = ThreadPoolExecutor(max_workers=self.cfg.planning_threads, thread_name_prefix="duet-plan")
        self.stats = {
            "connections": 0,
            "active": 0,
            "requests": 0,
            "errors": 0,
            "rejected_auth": 0,
            "disconnects": 0,
            "busy": 0,
        }
        self._stats_lock = threading.Lock()
        self._server = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None

    def _count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self.stats[key] += n

    # -------------------------------------------------------------- connection handling
    def _health(self, connection: ServerConnection, request: Request) -> Response | None:
        """``GET /healthz`` -> 200 ``ok`` over plain HTTP (load balancers, cluster launchers); no auth,
        no websocket, nothing about the model. Every other path goes on to the websocket handshake."""
        if request.path.split("?", 1)[0] != HEALTH_PATH:
            return None
        return connection.respond(http.HTTPStatus.OK, "ok\n")

    def _authorised(self, ws: ServerConnection) -> bool:
        if self.api_key is None:
            return True
        got = ws.request.headers.get("Authorization", "") if ws.request is not None else ""
        return hmac.compare_digest(got.encode(), f"Api-Key {self.api_key}".encode())

    async def _fail(self, ws: ServerConnection, reason: str, code: CloseCode) -> None:
        """Error frame with the reason, then close (both tolerate a client that already left)."""
        self._count("errors")
        log.warning("client %s: %s", ws.remote_address, reason)
        try:
            await ws.send(f"error: {reason}")
            await ws.close(code, reason[:120])
        except websockets.ConnectionClosed:
            pass

    async def _handler(self, ws: ServerConnection) -> None:
        if not self._authorised(ws):
            self._count("rejected_auth")
            log.warning("client %s: missing or wrong API key", ws.remote_address)
            await ws.close(CloseCode.POLICY_VIOLATION, "invalid API key")
            return
        with self._stats_lock:
            busy = self.stats["active"] >= self.cfg.max_connections
            if not busy:
                self.stats["active"] += 1
                self.stats["connections"] += 1
        if busy:
            self._count("busy")
            await self._fail(
                ws, f"server busy: {self.cfg.max_connections} clients connected", CloseCode.TRY_AGAIN_LATER
            )
            return
        loop = asyncio.get_running_loop()
        client = f"{ws.remote_address[0]}:{ws.remote_address[1]}" if ws.remote_address else "client"
        try:
            session = await loop.run_in_executor(self.pool, self.policy.new_session, client)
            await ws.send(codec.packb(self.policy.metadata()))
            await self._serve_session(ws, session, loop)
        except websockets.ConnectionClosed:
            self._count("disconnects")
            log.info("client %s disconnected", client)
        finally:
            self._count("active", -1)

    async def _serve_session(self, ws: ServerConnection, session, loop) -> None:
        while True:
            message = await ws.recv()
            t0 = time.perf_counter()
            self._count("requests")
            if isinstance(message, str):
                await self._fail(ws, "expected a binary msgpack frame, got a text frame", CloseCode.INVALID_DATA)
                return
            try:
                req = codec.unpackb(message, max_bytes=self.cfg.max_message_bytes)
                endpoint, payload = parse_request(req, self.policy)
            except (codec.CodecError, RequestError) as e:
                await self._fail(ws, str(e), CloseCode.INVALID_DATA)
                return
            try:
                if endpoint == "reset":
                    reply = await loop.run_in_executor(self.pool, session.reset, payload)
                else:
                    step = await loop.run_in_executor(self.pool, session.infer, payload)
                    reply = step.to_message()
                timing = {**dict.fromkeys(TIMING_KEYS, 0.0), **reply.get("server_timing", {})}
                reply["server_timing"] = {**timing, "infer_ms": 1000 * (time.perf_counter() - t0)}
                data = codec.packb(reply)
            except DuetError as e:
                await self._fail(ws, str(e), CloseCode.INVALID_DATA)
                return
            except Exception as e:  # a bug or a model failure: tell the client, keep the server up
                log.exception("client %s: internal error", session.client)
                await self._fail(ws, f"internal server error: {type(e).__name__}: {e}", CloseCode.INTERNAL_ERROR)
                return
            await ws.send(data)

    # -------------------------------------------------------------- lifecycle
    async def serve_async(self, ready: threading.Event | None = None) -> None:
        """Serve until :meth:`stop` is called."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._health,
            max_size=self.cfg.max_message_bytes,
            compression=None,
            ping_interval=60,
            ping_timeout=600,
            close_timeout=5,
        ) as server:
            self._server = server
            self.port = server.sockets[0].getsockname()[1]
            log.info(
                "duet openpi server on ws://%s:%d (api key %s)",
                self.host,
                self.port,
                "required" if self.api_key else "off",
            )
            if ready is not None:
                ready.set()
            await self._stop.wait()
        self.pool.shutdown(wait=False, cancel_futures=True)

    def serve_forever(self) -> None:
        """Blocking: serve in this thread until interrupted."""
        asyncio.run(self.serve_async())

    def start(self, timeout: float = 30.0) -> "OpenPIServer":
        """Serve from a background thread (tests, benchmarks); returns once the port is bound."""

        def run():
            try:
                asyncio.run(self.serve_async(self._started))
            except BaseException as e:  # surfaced by start()
                self._start_error = e
                self._started.set()

        self._thread = threading.Thread(target=run, name="duet-openpi-server", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout) or self._start_error is not None:
            raise DuetError(f"openpi server did not start on {self.host}:{self.port}: {self._start_error}")
        return self

    def wait(self) -> None:
        """Block until a server started with :meth:`start` has stopped."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(0.5)

    def stop(self, timeout: float = 10.0) -> None:
        """Stop a server started with :meth:`start` (or from another thread)."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> "OpenPIServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
