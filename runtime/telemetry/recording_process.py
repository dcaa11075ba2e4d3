"""An MCAP recording written by a child process, so a lockstep run computes on one core
while its recording is written on another.

``RecordingProcess`` takes what ``McapRecorder`` takes (telemetry structs, metadata,
attachments) and writes the same file, byte for byte: the run's process only encodes each
struct (msgspec, ~1 µs) and hands them over in batches; the child, forked from it (so it
has the robot model and the scene as they are), runs the ``McapRecorder`` — the MCAP
writer's Python (~13 µs a message here), the zstd chunks and the 3D scene, which cost a
lockstep run about as much as its controller. A full pipe holds the run back, so a slow
disk costs speed, never memory.

Errors tell the truth: an ``OSError`` of the child (a full disk) is raised in the run's
process at its next batch or at ``close``, as it would have been in-process; a child that
died is named with its exit code. The child ignores SIGINT and SIGTERM: it finishes the file
when the run's process closes it, or when that process dies (end of file on the pipe), so a
Ctrl-C, a SIGTERM to the process group or even a SIGKILL of the run leaves a whole file.
"""

from __future__ import annotations

import atexit
import gc
import multiprocessing
import pickle
import select
import signal
import sys
import weakref
from multiprocessing.connection import Connection
from pathlib import Path

import msgspec

from minihumanoid.runtime.telemetry.mcap_recorder import DEFAULT_CHUNK_BYTES, McapRecorder
from minihumanoid.runtime.telemetry.scene import Scene
from minihumanoid.runtime.telemetry.types import TOPIC_OF, TOPICS

# ~10 cycles of telemetry a batch: one pipe write per ~70 messages (a write costs ~20 µs)
BATCH_MESSAGES = 64
# how long close() waits for the child to write the file's end (its chunks, indexes, summary)
CLOSE_TIMEOUT_S = 120.0

_MESSAGE, _METADATA, _ATTACHMENT = 0, 1, 2
_IGNORED_BY_CHILD = {signal.SIGINT, signal.SIGTERM}
_RUNS_ENDS: weakref.WeakSet[Connection] = weakref.WeakSet()  # the sending ends open in this process
_DECODERS = {name: msgspec.json.Decoder(struct) for name, struct in TOPICS.items()}


class RecordingProcess:
    """An MCAP file written by a forked child; ``McapRecorder``'s interface for what a run
    writes. ``message_count`` and ``scene_rejected`` are the child's, known after ``close``."""

    def __init__(
        self,
        path: str | Path,
        robot: str,
        chunk_size: int = DEFAULT_CHUNK_BYTES,
        scene: Scene | None = None,
        start_ns: int = 0,
    ) -> None:
        self.path = Path(path)
        self.start_ns = start_ns
        self.message_count = 0
        self.scene_rejected: dict[str, int] = {}
        self._encoder = msgspec.json.Encoder()
        self._batch: list[tuple] = []
        self._closed = False
        self._error: Exception | None = None  # what the child reported, raised once reported
        self._with_scene = scene is not None
        context = multiprocessing.get_context("fork")  # the model and the scene as they are, at no cost
        receive, self._send = context.Pipe(duplex=False)
        self._results, report = context.Pipe(duplex=False)
        self._said = select.poll()  # (select.select refuses a descriptor past 1023)
        self._said.register(self._results.fileno(), select.POLLIN)
        for stream in (sys.stdout, sys.stderr):  # else the child's exit writes their buffers again
            stream.flush()
        self._process = context.Process(
            target=_serve,
            args=(receive, report, self.path, robot, chunk_size, scene, start_ns),
            name="mcap-recorder",
        )
        # blocked across the fork, so the child never runs a moment with their default
        # action (a Ctrl-C right after the start killed it before it ignored them)
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _IGNORED_BY_CHILD)
        _RUNS_ENDS.add(self._send)  # each child closes its copy, this one's own too (else no end of file)
        try:
            self._process.start()
        except BaseException:
            _RUNS_ENDS.discard(self._send)
            for end in (receive, report, self._send, self._results):
                end.close()
            raise
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        receive.close()  # the child's ends: closed here, so each side sees the other go
        report.close()
        # an interpreter that exits without close() still finishes the file (before
        # multiprocessing's own exit hook, which would wait for the child forever)
        atexit.register(self.close)

    @property
    def pid(self) -> int | None:
        """The writing child's process id."""
        return self._process.pid

    def write(self, message: msgspec.Struct, log_time_ns: int) -> None:
        """Record one telemetry struct at ``log_time_ns`` (handed over in the next batch)."""
        topic = TOPIC_OF.get(type(message))
        if topic is None:
            raise TypeError(f"{type(message).__name__} is not a telemetry struct")
        data = self._encoder.encode(message)
        if self._with_scene and b"null" in data:
            # NaN and inf encode as null, which does not decode back into the struct's float:
            # the scene gets the struct itself (rare: a fault's cycle; pickled as it is)
            self._batch.append((_MESSAGE, topic, data, log_time_ns, message))
        else:
            self._batch.append((_MESSAGE, topic, data, log_time_ns))
        if len(self._batch) >= BATCH_MESSAGES:
            self._hand_over()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._batch.append((_METADATA, name, {k: str(v) for k, v in data.items()}))

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None) -> None:
        """An attached file, logged at ``log_time_ns`` (default: the file's start)."""
        self._batch.append((_ATTACHMENT, name, media_type, data, log_time_ns))

    def _hand_over(self) -> None:
        if self._error is not None:  # as a file that failed keeps failing
            raise self._error
        if self._said.poll(0):  # the child said something: an error
            self._raise_reported()
        try:  # (plain pickle and one write: multiprocessing's send and poll cost ~3x more)
            self._send.send_bytes(pickle.dumps(self._batch, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError:  # the child is gone: say why
            self._raise_reported(wait_s=5.0)
            raise
        self._batch = []

    def _raise_reported(self, wait_s: float = 0.0, final: bool = False) -> None:
        """Raise what the child reported (an error), if it reported; its counts if it is done.
        ``final``: the file's end is due, so no word within ``wait_s`` is an error too."""
        if not self._results.poll(wait_s):
            if wait_s and not self._process.is_alive():
                self._fail(OSError(f"the recording process exited with code {self._process.exitcode}"))
            if final:
                self._fail(TimeoutError(f"the recording process did not finish {self.path} in {wait_s:g} s"))
            return
        try:
            kind, *detail = self._results.recv()
        except EOFError:  # died without a word (killed)
            self._process.join(wait_s or None)
            self._fail(OSError(f"the recording process exited with code {self._process.exitcode}"))
        if kind == "oserror":
            number, text, filename = detail
            self._fail(OSError(number, text, filename))
        if kind == "error":
            self._fail(RuntimeError(f"the recording process failed: {detail[0]}"))
        self.message_count, self.scene_rejected = detail

    def _fail(self, error: Exception) -> None:
        self._error = error
        raise error

    def close(self) -> None:
        """Hand over the rest, let the child finish the file, wait for it (raises its error,
        unless raised already)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        try:
            if self._error is None:
                if self._batch:
                    self._hand_over()
                self._send.close()  # end of file: the child writes the file's end and reports
                self._raise_reported(wait_s=CLOSE_TIMEOUT_S, final=True)
        finally:
            _RUNS_ENDS.discard(self._send)
            self._send.close()
            self._process.join(CLOSE_TIMEOUT_S)
            self._results.close()

    def __enter__(self) -> RecordingProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _serve(
    receive: Connection,
    report: Connection,
    path: Path,
    robot: str,
    chunk_size: int,
    scene: Scene | None,
    start_ns: int,
) -> None:
    """The child: write each batch until the run's process closes its end (or dies)."""
    for end in list(_RUNS_ENDS):  # its copies of the sending ends (its own run's, any other's):
        end.close()  # else a pipe would never end when the process sending on it goes
    for number in _IGNORED_BY_CHILD:  # the run's process decides when the file ends
        signal.signal(number, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _IGNORED_BY_CHILD)  # (blocked since the fork)
    gc.freeze()  # the inherited objects stay out of the collector (and their pages shared)
    try:
        with McapRecorder(path, robot, chunk_size=chunk_size, scene=scene, start_ns=start_ns) as recorder:
            while True:
                try:
                    batch = pickle.loads(receive.recv_bytes())
                except EOFError:
                    break
                for op in batch:
                    if op[0] == _MESSAGE:
                        topic, data, log_time_ns = op[1:4]
                        if scene is None:
                            message = None
                        else:  # the struct itself when it was sent (its JSON has a null)
                            message = op[4] if len(op) > 4 else _DECODERS[topic].decode(data)
                        recorder.write_encoded(topic, data, log_time_ns, message=message)
                    elif op[0] == _METADATA:
                        recorder.add_metadata(op[1], op[2])
                    else:
                        recorder.add_attachment(*op[1:])
        report.send(("done", recorder.message_count, recorder.scene_rejected))
    except OSError as exc:
        report.send(("oserror", exc.errno, exc.strerror or str(exc), exc.filename or str(path)))
    except Exception as exc:  # reported, so the run's process says what it was
        report.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        report.close()
