"""The inpaint pass's port, as any local user can reach it (issue 31, item 7).

A full file table must not stop the accept loop, silent peers must neither keep a thread each
nor stop the run's workers from being heard, and a peer with the key that sends something other
than (views, holes) gets a refusal or a closed connection, never a traceback in the server.
"""

from __future__ import annotations

import errno
import os
import socket
import threading
from multiprocessing.connection import Client

import numpy as np
import pytest

from mfsgen.synthesis import inpaint_model as im
from mfsgen.synthesis import inpaint_pass
from mfsgen.synthesis.inpaint_pass import InpaintPassError, InpaintServer
from tests.helpers import onnx_models as om

SPEC = {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 8}}


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> im.InpaintModel:
    path = om.make_conv_inpaint_like(tmp_path_factory.mktemp("inpaint") / "conv.onnx", width=4)
    return im.load_inpaint_model(im.InpaintModelSettings(model=str(path), spec=SPEC), threads=1)


@pytest.fixture
def batch() -> tuple[list[np.ndarray], list[np.ndarray]]:
    holes = np.zeros((24, 32), bool)
    holes[:, :5] = True
    return [np.full((24, 32, 3), 90, np.uint8)], [holes]


@pytest.fixture
def serve(model):
    """Starts servers of ``model``; each is stopped (and this thread's connection dropped) after the test."""
    servers: list[InpaintServer] = []

    def start() -> InpaintServer:
        servers.append(InpaintServer(model))
        return servers[-1]

    yield start
    inpaint_pass._forget()
    for server in servers:
        server.stop()


@pytest.fixture
def thread_tracebacks(monkeypatch) -> list[threading.ExceptHookArgs]:
    """What reached threading.excepthook during the test (an exception that ended a thread)."""
    seen: list[threading.ExceptHookArgs] = []
    monkeypatch.setattr(threading, "excepthook", seen.append)
    return seen


def served(server: InpaintServer, model: im.InpaintModel, batch) -> None:
    """A worker with the run's key gets the fill it would make inline."""
    filled = server.client().fill(*batch)
    np.testing.assert_array_equal(filled[0], model.fill(*batch)[0])


@pytest.mark.parametrize("code", [errno.EMFILE, errno.ENFILE, errno.ECONNABORTED])
def test_a_transient_accept_error_does_not_stop_the_accept_loop(code, model, batch, serve, monkeypatch, thread_tracebacks):
    accept = socket.socket.accept
    failures = iter([code, code, code])  # the file table is full for three tries

    def flaky(self):
        failure = next(failures, None)
        if failure is not None:
            raise OSError(failure, os.strerror(failure))
        return accept(self)

    monkeypatch.setattr(socket.socket, "accept", flaky)
    monkeypatch.setattr(inpaint_pass, "CONNECT_SECONDS", 5.0)  # a dead accept loop: the worker's handshake times out
    server = serve()
    served(server, model, batch)
    assert next(failures, None) is None and thread_tracebacks == []


def test_silent_peers_are_dropped_and_at_most_max_handshakes_are_heard_at_once(model, batch, serve, monkeypatch):
    monkeypatch.setattr(inpaint_pass, "HANDSHAKE_SECONDS", 0.3)
    monkeypatch.setattr(inpaint_pass, "MAX_HANDSHAKES", 3)
    challenge = inpaint_pass.deliver_challenge
    lock, now, most = threading.Lock(), [0], [0]

    def counted(connection, authkey):
        with lock:
            now[0] += 1
            most[0] = max(most[0], now[0])
        try:
            challenge(connection, authkey)
        finally:
            with lock:
                now[0] -= 1

    monkeypatch.setattr(inpaint_pass, "deliver_challenge", counted)
    server = serve()
    silent = [socket.create_connection(server.address, timeout=10) for _ in range(9)]  # connect, never answer
    try:
        for peer in silent:
            received = b""
            while chunk := peer.recv(4096):  # the challenge, then the server's end of the connection
                received += chunk
            assert received, "the server closed a connection without challenging it"
    finally:
        for peer in silent:
            peer.close()
    assert 1 <= most[0] <= 3
    served(server, model, batch)  # the run's workers are heard as before


@pytest.mark.parametrize(
    "request_",
    ["not a tuple", (1, 2, 3), ("views", "holes"), ([np.zeros((4, 4, 3), np.uint8)], []), ([1], [2]), None],
    ids=["string", "three-tuple", "strings", "unequal", "not-arrays", "none"],
)
def test_a_malformed_request_with_the_key_gets_a_refusal_not_a_traceback(request_, model, batch, serve, thread_tracebacks):
    server = serve()
    with Client(server.address, authkey=server.authkey) as peer:
        peer.send(request_)
        try:
            kind, detail = peer.recv()
        except EOFError:
            kind, detail = "closed", ""
    assert kind in ("refused", "closed"), (kind, detail)
    served(server, model, batch)
    assert thread_tracebacks == []


def test_bytes_that_do_not_unpickle_close_that_connection_only(model, batch, serve, thread_tracebacks):
    server = serve()
    with Client(server.address, authkey=server.authkey) as peer:
        peer.send_bytes(b"\x80\x05not a pickle")
        with pytest.raises((EOFError, ConnectionResetError)):
            peer.recv()
    served(server, model, batch)
    assert thread_tracebacks == []


def test_a_refusal_reaches_the_worker_as_a_run_level_error(model, serve):
    server = serve()
    client = server.client()
    with pytest.raises(InpaintPassError, match="refused a request: expected as many views as holes"):
        client.fill([np.zeros((8, 8, 3), np.uint8)], [])
