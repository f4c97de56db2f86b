"""The inpaint pass: the model fill's network in one session, in the run's process, serving the workers.

With ``executor.inpaint: pass`` (or ``auto`` on an accelerator) the inpainting network of
``synthesis.fill: inpaint_model`` runs only where the runner opened it at start-up: the synthesis
step's service (:class:`InpaintService`). A server here listens on 127.0.0.1, on a port the
system picks, behind a random key made for the run (nothing is written anywhere); each shard
task's synthesis step is given an :class:`InpaintClient` (``StepResources.provided``), which sends
one synthesis batch's right views and holes and returns the filled views, so workers never load
the network. Each request gets the call an inline worker makes (``InpaintModel.fill`` on that
batch, cache included), one request at a time on the one session: batches from several workers
are not merged, so every inference call sees the views an inline run's would, and the bytes do
not depend on the number of workers or on timing.

An exception inside ``fill`` goes back to the worker and is raised there, as inline (its samples
fail with the same reason code). A server that cannot be reached, or that closes the connection,
is a run-level error (:class:`InpaintPassError`). Any local user can connect to the port: the
accept loop outlives a full file table (it backs off and retries), an unauthenticated peer has
``HANDSHAKE_SECONDS`` to prove the key and at most ``MAX_HANDSHAKES`` are heard at once, and a
request that is not (views, holes) gets a refusal, never a traceback. See docs/inpaint.md, "The
inpaint pass".

Why not ``multiprocessing.managers``: its server does the key handshake inside
``Listener.accept()``, in its one accepting thread and with no time limit (one silent peer stops
every later worker), retries a failing ``accept()`` (EMFILE) in a tight loop without backing off,
and starts a thread for every connection without bound. The pieces it is built from are used here
(``multiprocessing.connection``: framing, the HMAC challenge) with those three kept in check.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import pickle
import secrets
import socket
import struct
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import AuthenticationError
from multiprocessing.connection import Connection, Listener, answer_challenge, deliver_challenge
from typing import Any

import numpy as np

from mfsgen.common.steps import Service, ServiceError, ServiceRun, ServiceSetup, StepResources
from mfsgen.onnx import network
from mfsgen.onnx.serving import NetworkService
from mfsgen.synthesis.inpaint_model import PROVIDED_KEY, InpaintModel, InpaintModelSettings, inpaint_network

log = logging.getLogger("mfsgen")
HOST = "127.0.0.1"
# The pass's name: its key in StepResources.provided, summary.json and executor (executor.inpaint).
NAME = PROVIDED_KEY
# Seconds to connect and to exchange the key; an answer itself has no limit (a batch may wait
# behind other workers' batches, each a full inference on a CPU).
CONNECT_SECONDS = 10.0
# Seconds an unauthenticated peer has to complete the key exchange, and how many are heard at
# once (the others wait in the listen backlog): a local user cannot tie up the server's threads.
HANDSHAKE_SECONDS = 10.0
MAX_HANDSHAKES = 16
# accept() errors that say "not now" (no free descriptor, a peer gone before it was accepted):
# retried after a pause that doubles from the first to the second value (seconds).
TRANSIENT_ACCEPT_ERRORS = frozenset({errno.EMFILE, errno.ENFILE, errno.ECONNABORTED, errno.ENOBUFS, errno.ENOMEM, errno.EINTR})
ACCEPT_BACKOFF = (0.01, 1.0)
_CLOSED = (EOFError, OSError, AuthenticationError)


class InpaintPassError(ServiceError):
    """The inpaint pass cannot serve the workers (the run stops with this message)."""


def resolve_mode(setup: ServiceSetup, model: Any) -> str:
    """``inline`` or ``pass`` for ``executor.inpaint``; model: the run's inpainting network (None:
    the pipeline has no model fill). ``auto`` is ``pass`` when the session's first provider is an
    accelerator, unless the executor's workers are remote (they cannot reach this process)."""
    setting = setup.mode(NAME)
    if model is None:
        if setting == "pass":
            raise InpaintPassError(
                "executor.inpaint: 'pass' needs a model fill (synthesis.fill: inpaint_model with its model); "
                "this pipeline has none"
            )
        return "inline"
    if setting == "pass" and setup.remote:
        raise InpaintPassError(
            f"executor.inpaint: 'pass' serves the network from this process on {HOST}, which the workers of "
            f"{setup.workers} cannot reach; use executor.inpaint: inline (each worker opens its own session, on its "
            "own GPU where it has one)"
        )
    return "inline" if setting == "auto" and setup.remote else network.resolve_mode(setting, model.providers)


class InpaintService(Service):
    """The model fill as the synthesis step's service: its network's name and SHA-256 (the dataset
    card names them from the summary) and where it runs. model: the start-up network the pass
    serves with (None inline: the workers load their own, and this process keeps no reference to
    its session)."""

    def __init__(self, name: str, sha256: str, mode: str, model: InpaintModel | None = None) -> None:
        super().__init__(NAME, mode)
        self.model_name, self.sha256, self.model = name, sha256, model
        self._server: InpaintServer | None = None
        self._report: dict[str, Any] = {}

    def start(self, run: ServiceRun) -> InpaintClient | None:
        if self.model is None:
            return None
        try:
            self._server = InpaintServer(self.model)
        except OSError as error:
            raise InpaintPassError(f"the inpaint pass cannot listen on {HOST}: {error}") from error
        return self._server.client()

    def stop(self, completed: bool) -> None:
        """The server stops (threads joined, port closed) however the tasks ended."""
        if self._server is not None:
            _forget()  # this thread's connection, when the shards ran here (the sequential executor)
            self._server.stop()
            self._report = self._server.summary()
            self._server = None

    def summary(self) -> dict[str, Any]:
        """``summary.json``'s ``inpaint``."""
        return {"mode": self.mode, "model": self.model_name, "model_sha256": self.sha256, **self._report}


def inpaint_service(settings: InpaintModelSettings | None, resources: StepResources, setup: ServiceSetup) -> Service | None:
    """The service of a model fill's network ``settings`` (None: the pipeline has none) with its
    mode; InpaintPassError for a mode it cannot have. The network is the one start-up loaded."""
    model = None if settings is None else inpaint_network(settings, resources)
    if model is not None and setup.networks is not None and network.resolve_mode(setup.mode(NAME), model.providers) == "pass":
        return NetworkService(NAME, model, setup.networks, lambda served: served)  # Ray actors hold the session
    mode = resolve_mode(setup, model)
    if model is None:
        return None
    return InpaintService(model.name, model.sha256, mode, model if mode == "pass" else None)


# ---------------------------------------------------------------------------------------------
# Client (in the workers)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InpaintClient:
    """A worker's model fill (an ``Inpainter``): each call sends one batch to the pass and returns
    what it filled. Picklable (the address and key); each thread opens its connection on first
    use and keeps it for the run."""

    address: tuple[str, int]
    authkey: bytes = field(repr=False)
    name: str
    sha256: str

    @property
    def where(self) -> str:
        return f"{self.address[0]}:{self.address[1]}"

    def fill(self, images: Sequence[np.ndarray], holes: Sequence[np.ndarray]) -> list[np.ndarray]:
        connection = _connection(self)
        try:
            connection.send((list(images), list(holes)))
            kind, value = connection.recv()
        except _CLOSED as error:
            _forget()
            raise InpaintPassError(
                f"the inpaint pass at {self.where} closed the connection ({type(error).__name__}: {error}): "
                "the run's process stopped serving model fills"
            ) from error
        if kind == "raised":
            raise value  # what the network's fill raised: the samples fail as in an inline run
        if kind == "refused":
            raise InpaintPassError(f"the inpaint pass at {self.where} refused a request: {value}")
        return value

    def for_shard(self, run: ServiceRun, shard: int) -> InpaintClient:
        return self


_thread = threading.local()  # this thread's (client, connection)


def _connection(client: InpaintClient) -> Connection:
    cached: tuple[InpaintClient, Connection] | None = getattr(_thread, "connection", None)
    if cached is not None and cached[0] == client:
        return cached[1]
    _forget()  # another run's server
    connection = _connect(client)
    _thread.connection = (client, connection)
    return connection


def _forget() -> None:
    cached = getattr(_thread, "connection", None)
    _thread.connection = None
    if cached is not None:
        cached[1].close()


def _timeval(seconds: float) -> bytes:
    """A ``struct timeval`` for SO_RCVTIMEO (0: no limit)."""
    return struct.pack("ll", int(seconds), int(seconds % 1 * 1e6))


def _connect(client: InpaintClient) -> Connection:
    """A connection that has exchanged the run's key (``multiprocessing.connection.Client``'s
    handshake), within CONNECT_SECONDS: a server that is gone or stuck is an error, never a hang."""
    try:
        sock = socket.create_connection(client.address, timeout=CONNECT_SECONDS)
    except OSError as error:
        raise InpaintPassError(
            f"cannot reach the inpaint pass at {client.where} ({error}): the run's process is gone or stopped serving model fills"
        ) from error
    sock.settimeout(None)  # Connection reads a blocking descriptor; the kernel's timeout bounds the handshake
    connection = Connection(sock.detach())
    try:
        with _receive_timeout(connection, CONNECT_SECONDS):
            answer_challenge(connection, client.authkey)
            deliver_challenge(connection, client.authkey)
    except _CLOSED as error:
        connection.close()
        raise InpaintPassError(
            f"the inpaint pass at {client.where} did not complete its key handshake (no answer within "
            f"{CONNECT_SECONDS:g} s, or not this run's key: {type(error).__name__}: {error})"
        ) from error
    return connection


# ---------------------------------------------------------------------------------------------
# Server (in the run's process)
# ---------------------------------------------------------------------------------------------


def portable(error: Exception) -> Exception:
    """``error`` if it survives pickling as itself, else a RuntimeError with its type and text."""
    try:
        copy = pickle.loads(pickle.dumps(error))
    except Exception:  # noqa: BLE001 - any failure to pickle or rebuild it
        copy = None
    return error if type(copy) is type(error) else RuntimeError(f"{type(error).__name__}: {error}")


@contextmanager
def _receive_timeout(connection: Connection, seconds: float) -> Iterator[None]:
    """Reads of ``connection`` fail (OSError) after ``seconds`` without data, inside the block."""
    with socket.fromfd(connection.fileno(), socket.AF_INET, socket.SOCK_STREAM) as view:
        view.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _timeval(seconds))
        try:
            yield
        finally:
            with contextlib.suppress(OSError):  # closed by the block
                view.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _timeval(0))


def malformed(request: Any) -> str | None:
    """What is wrong with a request that is not (views, holes): two lists of as many arrays."""
    if not (isinstance(request, tuple) and len(request) == 2 and all(isinstance(part, list) for part in request)):
        return f"expected (views, holes), two lists of arrays; got {type(request).__name__}"
    views, holes = request
    if len(views) != len(holes) or not all(isinstance(a, np.ndarray) for a in (*views, *holes)):
        return "expected as many views as holes, each a numpy array"
    return None


class InpaintServer:
    """Serves ``model.fill`` to the run's workers: a thread accepts connections on 127.0.0.1 and
    one thread per connection answers its requests, one request at a time on the session."""

    def __init__(self, model: InpaintModel) -> None:
        self.model = model
        self.authkey = secrets.token_bytes(32)
        self._listener = Listener((HOST, 0), "AF_INET")
        self.address: tuple[str, int] = self._listener.address
        self._session = threading.Lock()  # one request at a time: one session per device
        self._lock = threading.Lock()  # the connections, their threads and the stop flag
        self._handshakes = threading.BoundedSemaphore(MAX_HANDSHAKES)
        self._stopping = threading.Event()  # ends an accept back-off early
        self._connections: dict[threading.Thread, Connection] = {}
        self.requests = self.views = 0
        self.seconds = 0.0
        self._acceptor = threading.Thread(target=self._accept, name="mfsgen-inpaint-accept", daemon=True)
        self._acceptor.start()

    def client(self) -> InpaintClient:
        return InpaintClient(self.address, self.authkey, self.model.name, self.model.sha256)

    def _accept(self) -> None:
        pause = ACCEPT_BACKOFF[0]
        while not self._stopping.is_set():
            self._handshakes.acquire()  # released once the connection has proved the key, or failed to
            try:
                connection = self._listener.accept()
            except OSError as error:
                self._handshakes.release()
                if self._stopping.is_set():
                    return  # the listener is closed
                if error.errno not in TRANSIENT_ACCEPT_ERRORS:
                    log.error("the inpaint pass stops accepting workers: accept() failed: %s", error)
                    return
                log.warning("the inpaint pass could not accept a worker (%s); trying again in %.2f s", error, pause)
                self._stopping.wait(pause)
                pause = min(2 * pause, ACCEPT_BACKOFF[1])
                continue
            pause = ACCEPT_BACKOFF[0]
            with self._lock:
                if self._stopping.is_set():
                    connection.close()
                    self._handshakes.release()
                    return
                thread = threading.Thread(target=self._serve, args=(connection,), name="mfsgen-inpaint-serve", daemon=True)
                self._connections[thread] = connection
                thread.start()

    def _handshake(self, connection: Connection) -> bool:
        """Whether the peer proved the run's key within HANDSHAKE_SECONDS (frees its slot)."""
        try:
            with _receive_timeout(connection, HANDSHAKE_SECONDS):
                deliver_challenge(connection, self.authkey)
                answer_challenge(connection, self.authkey)
            return True
        except _CLOSED:
            return False  # not the run's key, silent, or gone
        finally:
            self._handshakes.release()

    def _serve(self, connection: Connection) -> None:
        try:
            if not self._handshake(connection):
                return
            while True:
                request = connection.recv()
                problem = malformed(request)
                connection.send(("refused", problem) if problem else self._answer(*request))
        except _CLOSED:
            pass  # the worker is done, or the server stops
        except Exception as error:  # noqa: BLE001 - bytes that do not unpickle: drop that peer, serve the others
            log.warning("the inpaint pass closed a connection that sent an unreadable request: %s", error)
        finally:
            with self._lock:
                self._connections.pop(threading.current_thread(), None)
                connection.close()

    def _answer(self, images: list[np.ndarray], holes: list[np.ndarray]) -> tuple[str, Any]:
        with self._session:
            started = time.perf_counter()
            try:
                return "filled", self.model.fill(images, holes)
            except Exception as error:  # noqa: BLE001 - raised in the worker, whose samples fail as inline
                return "raised", portable(error)
            finally:
                self.requests += 1
                self.views += len(images)
                self.seconds += time.perf_counter() - started

    def stop(self) -> None:
        """Stop accepting, end every connection (a thread blocked reading one returns) and join
        the threads; the port is closed when this returns."""
        with self._lock:
            self._stopping.set()
            for connection in self._connections.values():
                _shut(connection)  # handshakes end too, freeing the slot the acceptor may wait for
        with contextlib.suppress(OSError):  # the acceptor has returned already
            socket.create_connection(self.address, timeout=CONNECT_SECONDS).close()  # wakes accept()
        self._acceptor.join()
        self._listener.close()
        with self._lock:
            threads = list(self._connections)
            for connection in self._connections.values():
                _shut(connection)
        for thread in threads:
            thread.join()

    def summary(self) -> dict[str, Any]:
        return {"requests": self.requests, "views": self.views, "seconds": round(self.seconds, 3)}


def _shut(connection: Connection) -> None:
    """Shut the connection's socket down (its reader sees the end; the fd is closed by its thread)."""
    try:
        with socket.fromfd(connection.fileno(), socket.AF_INET, socket.SOCK_STREAM) as view:
            view.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass  # already closed by its side
