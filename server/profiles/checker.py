"""The rule-base checks of a save, in a child process.

A check of a changed controller is ~1.3 ms of CPU in small numpy operations (core_fuzzy's own
cache answers an unchanged one). In the server's process it holds the interpreter lock that
the event loop, every other request and the real-time device loops need -- the reason
experiments run in a child too -- and in several threads at once the lock changes hands so
often that each check costs 2-2.5 times as much (measured with 2-8 threads). So a changed
controller is checked by one child process, one check at a time, while the request's thread
waits without the lock; the parent keeps the results of recent specs, as core_fuzzy's cache
would.

The child is a pure function of the spec, running ``core_fuzzy.checks.check`` as this process
would: the findings are the same. Until the child has started (in the background, on the
first profile request) and if it ever fails, checks run here, one at a time, as before.

The child is a plain ``python -m server.profiles.checker FD_IN FD_OUT`` (not multiprocessing:
spawn re-imports the parent's main module, whatever that is); requests and answers are
length-prefixed JSON on two pipes of its own."""

from __future__ import annotations

import json
import logging
import os
import select
import struct
import subprocess
import sys
import threading
from collections import OrderedDict

from pydantic import TypeAdapter

from core_fuzzy.checks import check, check_json
from core_fuzzy.findings import Finding
from core_fuzzy.spec import ControllerSpec

log = logging.getLogger(__name__)

#: Results kept in the parent, by spec JSON (core_fuzzy keeps as many).
CACHE_SIZE = 512
#: A check takes milliseconds; a child that has not answered in this long is taken for hung.
ANSWER_TIMEOUT_S = 30.0
#: Starting takes a second or two (imports, numba's cached kernels); past this it has failed.
START_TIMEOUT_S = 120.0
_LENGTH = struct.Struct("!I")


def _read_exactly(fd: int, n: int, timeout: float | None) -> bytes:
    out = bytearray()
    while len(out) < n:
        if timeout is not None and not select.select([fd], [], [], timeout)[0]:
            raise TimeoutError("no answer")
        chunk = os.read(fd, n - len(out))
        if not chunk:
            raise EOFError("pipe closed")
        out += chunk
    return bytes(out)


def _read_frame(fd: int, timeout: float | None = None) -> bytes:
    (n,) = _LENGTH.unpack(_read_exactly(fd, _LENGTH.size, timeout))
    return _read_exactly(fd, n, timeout)


def _write_frame(fd: int, data: bytes) -> None:
    view = memoryview(_LENGTH.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


#: Findings as the child sends them: a JSON list, written and read by pydantic's own (Rust)
#: serialiser, ~4x quicker than building dicts for ``json`` and models from them.
_FINDINGS = TypeAdapter(list[Finding])


def serve(fd_in: int, fd_out: int) -> None:
    """The child: a spec's JSON in, its findings as a JSON list (or the error's name as a
    JSON string) out, until the parent closes the pipe."""
    check_json(_demo_spec())  # load numba's kernels first
    _write_frame(fd_out, b'"ready"')
    while True:
        try:
            spec_json = _read_frame(fd_in)
        except (EOFError, OSError):
            return
        try:
            # The parent sends model_dump_json text: validated once, as check's cache would.
            answer = _FINDINGS.dump_json(check_json(spec_json.decode()))
        except Exception as exc:  # the parent checks again in-process, and raises there
            answer = json.dumps(exc.__class__.__name__).encode()
        _write_frame(fd_out, answer)


def _demo_spec() -> str:
    from core_fuzzy.presets import f_Ed

    return f_Ed().model_dump_json()


class Checker:
    """``check`` through one child process (thread-safe; one check at a time)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # one request and one answer on the pipes at a time
        self._process: subprocess.Popen[bytes] | None = None
        self._to_child: int | None = None
        self._from_child: int | None = None
        self._starting = False
        self._cache: OrderedDict[str, tuple[Finding, ...]] = OrderedDict()

    @property
    def ready(self) -> bool:
        return self._to_child is not None

    def warm(self) -> None:
        """Start the child in the background if it is not there (cheap when it is): the
        profile routes call this, so that it is ready by the first save."""
        # Never waits for the lock (a check may hold it): the event loop calls this.
        if not self.ready and not self._starting and self._lock.acquire(blocking=False):
            try:
                self._start()
            finally:
                self._lock.release()

    def check(self, spec: ControllerSpec) -> list[Finding]:
        spec_json = spec.model_dump_json()
        hit = self._cache.get(spec_json)
        if hit is not None:
            return list(hit)
        with self._lock:
            found = self._remote(spec_json)
            if found is None:
                found = check(spec)
            self._cache[spec_json] = tuple(found)
            while len(self._cache) > CACHE_SIZE:
                self._cache.popitem(last=False)
        return list(found)

    def _remote(self, spec_json: str) -> list[Finding] | None:
        """The child's findings, or None if it is not (yet, or any more) there or raised."""
        if self._to_child is None or self._from_child is None:
            self._start()
            return None
        try:
            _write_frame(self._to_child, spec_json.encode())
            answer = _read_frame(self._from_child, ANSWER_TIMEOUT_S)
            if not answer.startswith(b"["):  # it raised: let the in-process check raise it
                return None
            return _FINDINGS.validate_json(answer)
        except (EOFError, OSError, ValueError):  # TimeoutError is an OSError
            log.warning("the checks' child process is gone or hung; checking in-process")
            self._stop()
            return None

    def _start(self) -> None:
        """Start the child in a background thread (call with the lock held)."""
        if self._starting or self.ready:
            return
        self._starting = True

        def start() -> None:
            fds: list[int] = []
            process = None
            try:
                child_in, to_child = os.pipe()
                fds += (child_in, to_child)
                from_child, child_out = os.pipe()
                fds += (from_child, child_out)
                env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
                process = subprocess.Popen(
                    [sys.executable, "-m", "server.profiles.checker", str(child_in),
                     str(child_out)], pass_fds=(child_in, child_out), env=env,
                    stdin=subprocess.DEVNULL)
                for fd in (child_in, child_out):  # the child's ends are the child's now
                    os.close(fd)
                    fds.remove(fd)
                if _read_frame(from_child, START_TIMEOUT_S) != b'"ready"':
                    raise RuntimeError("unexpected first message")
            except Exception:
                log.exception("could not start the checks' child process; checking "
                              "in-process")
                for fd in fds:
                    os.close(fd)
                if process is not None:
                    process.kill()
                    process.wait()
                return  # _starting stays set: no retry loop
            with self._lock:
                self._process, self._to_child, self._from_child = process, to_child, from_child
                self._starting = False

        threading.Thread(target=start, name="exotune-checks-start", daemon=True).start()

    def _stop(self) -> None:
        """Close the pipes and end the child (call with the lock held, or when done)."""
        for fd in (self._to_child, self._from_child):
            if fd is not None:
                os.close(fd)
        self._to_child = self._from_child = None
        if self._process is not None:
            self._process.kill()  # it reads EOF and ends anyway, unless it hangs
            self._process.wait()
            self._process = None
        self._starting = False  # start a new child on the next check


checker = Checker()


if __name__ == "__main__":
    serve(int(sys.argv[1]), int(sys.argv[2]))
