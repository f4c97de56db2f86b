"""The inpaint pass: the model fill's network in one session, in the run's process, serving the workers.

With ``executor.inpaint: pass`` (or ``auto`` on an accelerator) the inpainting network of
``synthesis.fill: inpaint_model`` runs only where the runner opened it at start-up. A server here
listens on 127.0.0.1, on a port the system picks, behind a random key made for the run (nothing
is written anywhere); each shard task's synthesis step is given an :class:`InpaintClient`
(``StepResources.provided``), which sends one synthesis batch's right views and holes and returns
the filled views, so workers never load the network. Each request gets the call an inline worker
makes (``InpaintModel.fill`` on that batch, cache included), one request at a time on the one
session: batches from several workers are not merged, so every inference call sees the views an
inline run's would, and the bytes do not depend on the number of workers or on timing.

An exception inside ``fill`` goes back to the worker and is raised there, as inline (its samples
fail with the same reason code). A server that cannot be reached, or that closes the connection,
is a run-level error (:class:`InpaintPassError`). See docs/inpaint.md, "The inpaint pass".
"""

from __future__ import annotations

import contextlib
import pickle
import secrets
import socket
import struct
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from multiprocessing import AuthenticationError
from multiprocessing.connection import Connection, Listener, answer_challenge, deliver_challenge
from typing import Any

import numpy as np

from mfsgen.common.failures import RunLevelError
from mfsgen.common.steps import StepResources
from mfsgen.onnx import network
from mfsgen.runner.executors import ExecutorSettings
from mfsgen.runner.manifest import ResolvedManifest
from mfsgen.runner.shard import RunContext
from mfsgen.synthesis.inpaint_model import InpaintModel, inpaint_network, model_fill

HOST = "127.0.0.1"
# Seconds to connect and to exchange the key; an answer itself has no limit (a batch may wait
# behind other workers' batches, each a full inference on a CPU).
CONNECT_SECONDS = 10.0
_CLOSED = (EOFError, OSError, AuthenticationError)


class InpaintPassError(RunLevelError):
    """The inpaint pass cannot serve the workers (the run stops with this message)."""


def resolve_mode(executor: ExecutorSettings, model: Any) -> str:
    """``inline`` or ``pass`` for ``executor.inpaint``; model: the run's inpainting network (None:
    the pipeline has no model fill). ``auto`` is ``pass`` when the session's first provider is an
    accelerator, except on a Dask cluster given by address, whose workers cannot reach this process."""
    setting, remote = executor.inpaint, executor.backend == "dask" and executor.address is not None
    if model is None:
        if setting == "pass":
            raise InpaintPassError(
                "executor.inpaint: 'pass' needs a model fill (synthesis.fill: inpaint_model with its model); "
                "this pipeline has none"
            )
        return "inline"
    if setting == "pass" and remote:
        raise InpaintPassError(
            f"executor.inpaint: 'pass' serves the network from this process on {HOST}, which the workers of the Dask "
            f"cluster at {executor.address} cannot reach; use executor.inpaint: inline (each worker opens its own "
            "session, on its own GPU where it has one)"
        )
    return "inline" if setting == "auto" and remote else network.resolve_mode(setting, model.providers)


@dataclass
class ModelFill:
    """The run's model fill: its network's name and SHA-256 and where it runs. model: the
    start-up network the pass serves with (None inline: the workers load their own, and this
    process keeps no reference to its session). report: the pass's requests, views and seconds."""

    name: str
    sha256: str
    mode: str
    model: InpaintModel | None = None
    report: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """``summary.json``'s ``inpaint`` (the dataset card names the model from it)."""
        return {"mode": self.mode, "model": self.name, "model_sha256": self.sha256, **self.report}


def start_up(manifest: ResolvedManifest, resources: StepResources) -> ModelFill | None:
    """The run's model fill (None: none) with its mode; InpaintPassError for a mode it cannot have.
    The network is the one start-up loaded (``check_inpaint_model``), from ``resources``."""
    settings = model_fill(manifest.settings("synthesis")) if manifest.has_step("synthesis") else None
    model = None if settings is None else inpaint_network(settings, resources)
    mode = resolve_mode(manifest.executor, model)
    if model is None:
        return None
    return ModelFill(model.name, model.sha256, mode, model if mode == "pass" else None)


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
        return value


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
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _timeval(CONNECT_SECONDS))
    connection = Connection(sock.detach())
    try:
        answer_challenge(connection, client.authkey)
        deliver_challenge(connection, client.authkey)
        with socket.fromfd(connection.fileno(), socket.AF_INET, socket.SOCK_STREAM) as view:
            view.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _timeval(0))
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
        self._connections: dict[threading.Thread, Connection] = {}
        self._stopped = False
        self.requests = self.views = 0
        self.seconds = 0.0
        self._acceptor = threading.Thread(target=self._accept, name="mfsgen-inpaint-accept", daemon=True)
        self._acceptor.start()

    def client(self) -> InpaintClient:
        return InpaintClient(self.address, self.authkey, self.model.name, self.model.sha256)

    def _accept(self) -> None:
        while True:
            try:
                connection = self._listener.accept()
            except OSError:
                return  # the listener is closed
            with self._lock:
                if self._stopped:
                    connection.close()
                    return
                thread = threading.Thread(target=self._serve, args=(connection,), name="mfsgen-inpaint-serve", daemon=True)
                self._connections[thread] = connection
                thread.start()

    def _serve(self, connection: Connection) -> None:
        try:
            deliver_challenge(connection, self.authkey)
            answer_challenge(connection, self.authkey)
            while True:
                images, holes = connection.recv()
                connection.send(self._answer(images, holes))
        except _CLOSED:
            pass  # the worker is done, the server stops, or the caller did not have the run's key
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
            self._stopped = True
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


@contextmanager
def serving(fill: ModelFill | None, context: RunContext) -> Iterator[RunContext]:
    """The context shard tasks get while the block runs: with the pass, ``context`` with its
    client, and the server stops (threads joined, port closed) however the block ends; else
    ``context`` as it is."""
    if fill is None or fill.model is None:
        yield context
        return
    try:
        server = InpaintServer(fill.model)
    except OSError as error:
        raise InpaintPassError(f"the inpaint pass cannot listen on {HOST}: {error}") from error
    try:
        yield replace(context, inpaint_pass=server.client())
    finally:
        _forget()  # this thread's connection, when the shards ran here (the sequential executor)
        server.stop()
        fill.report.update(server.summary())
