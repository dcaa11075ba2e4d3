"""The recorder (``minihumanoid record``): its own process, subscribed to the robot's
telemetry over Zenoh, writing MCAP (DESIGN §11).

* zstd chunks of 128 KiB, and a flush every second: killed with SIGKILL, the file loses at
  most the last second;
* rotation by size (``--split-size MB``) and duration (``--split-duration S``);
* metadata: the configuration file and versions; the URDF as an attachment;
* unfinished files in the output directory are salvaged at start (``salvage.py``);
* each message is decoded as its topic's schema (``telemetry/types.py``) before it is
  written: a malformed or hostile one (not JSON, another shape, over 1 MiB, an unknown
  topic under the robot's keys) is counted and skipped, never recorded and never fatal;
* at close, a ``reconciliation`` metadata record: per topic the messages recorded and the
  gaps in the publisher's sequence numbers (lost between publisher and recorder), the
  messages rejected by reason, and the daemon's own counts (offered, published, dropped
  at its queue) from its last ``publisher`` message.

Samples wait in Zenoh's FIFO channel; the recorder's main thread pulls and writes them.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import logging
import math
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import msgspec
import zenoh

from minihumanoid import __version__
from minihumanoid.controllers.robot_model import RobotModel, default_urdf_path, load_robot_model
from minihumanoid.runtime.telemetry.mcap_recorder import McapRecorder
from minihumanoid.runtime.telemetry.salvage import (
    RECOVERED_SUFFIX,
    NotMcapError,
    is_finished,
    recovered_path,
    salvage,
)
from minihumanoid.runtime.telemetry.scene import Scene
from minihumanoid.runtime.telemetry.types import (
    DEFAULT_ROBOT_NAME,
    KEY_PREFIX,
    RECORDER_SCENE_RATE_HZ,
    TOPICS,
    TelemetryDecoder,
    TelemetryRejected,
)
from minihumanoid.runtime.zenoh_link import ATTACHMENT, close_session, open_session, telemetry_key

log = logging.getLogger("minihumanoid.recorder")

FLUSH_INTERVAL_S = 1.0
REJECTION_LOG_INTERVAL_S = 1.0
CHANNEL_CAPACITY = 1 << 16  # samples (~20 s of telemetry at 250 Hz) waiting for the writer
IDLE_SLEEP_S = 1e-3


@dataclass
class TopicTally:
    recorded: int = 0
    gaps: int = 0  # sequence numbers never received
    last_sequence: int = 0


@dataclass
class RecorderOptions:
    out_dir: Path
    robot: str = DEFAULT_ROBOT_NAME
    key_prefix: str = KEY_PREFIX
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_config: str = ""  # a Zenoh configuration file under the session (TLS, mTLS)
    split_size_bytes: int | None = None
    split_duration_s: float | None = None
    config_text: str = ""
    # the controller's parameter tree the configuration resolves to (JSON: controllers/params.py),
    # recorded as the lockstep records its own, so a daemon run's figures read it back
    controller_json: str = ""
    urdf_path: str = field(default_factory=lambda: str(default_urdf_path()))
    scene_rate_hz: float = RECORDER_SCENE_RATE_HZ  # the 3D scene's rate; 0: none


def held_by_a_live_recorder(path: Path) -> bool:
    """Whether another process's recorder holds ``path`` open (its ``flock``)."""
    try:
        with path.open("rb") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    except BlockingIOError:
        return True
    except OSError:
        return False
    return False


class Recorder:
    """Subscribe, write, rotate, reconcile."""

    def __init__(self, options: RecorderOptions) -> None:
        self.options = options
        self.files: list[Path] = []
        self._file: McapRecorder | None = None
        self._opened_at = 0.0
        self._tally: dict[str, TopicTally] = {}
        self._last_publisher: dict | None = None
        # each topic's own schema: a message is recorded only as what it claims to be
        self._decoder = TelemetryDecoder()
        self._encoder = msgspec.json.Encoder()
        self._topic_root = telemetry_key(options.key_prefix, options.robot, "")
        self._prefix_len = len(self._topic_root)
        self.rejected: dict[str, int] = {}  # "topic: reason" -> messages not recorded
        self._rejection_logged = -math.inf
        self._robot = self._scene_robot(options.urdf_path) if options.scene_rate_hz > 0 else None

    @staticmethod
    def _scene_robot(urdf_path: str) -> RobotModel | None:
        """The robot the 3D scene is drawn from; None (recording without the scene, said
        once) when its URDF does not load as a robot of ours."""
        try:
            return load_robot_model(urdf_path)
        except (OSError, ValueError, RuntimeError) as exc:
            log.warning("recording without the 3D scene: %s", exc)
            return None

    # ---- files ------------------------------------------------------------------------
    def salvage_unfinished(self) -> list[str]:
        """Salvage every unfinished ``*.mcap`` of the output directory; their paths."""
        done = []
        for path in sorted(self.options.out_dir.glob("*.mcap")):
            recovered = recovered_path(path)
            if path.name.endswith(RECOVERED_SUFFIX) or is_finished(path):
                continue
            if recovered.exists() and is_finished(recovered):
                continue  # salvaged at an earlier start; the original is kept as it was
            if held_by_a_live_recorder(path):
                log.info("%s is being written by another recorder: left to it", path.name)
                continue
            try:
                result = salvage(path, recovered)
            except (NotMcapError, OSError) as exc:  # not ours to fix: left as it is
                log.warning("not salvaged: %s", exc)
                continue
            log.warning(
                "salvaged unfinished %s into %s: %d messages (%s); the original kept",
                path.name,
                recovered.name,
                result.messages,
                result.stopped_at,
            )
            done.append(str(recovered))
        return done

    def _open(self) -> None:
        o = self.options
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
        for index in itertools.count(len(self.files)):  # another recorder's file of this second: the next
            path = self.options.out_dir / f"{self.options.robot}-{stamp}-{index:03d}.mcap"
            try:
                scene = None if self._robot is None else Scene(self._robot, o.robot, o.scene_rate_hz)
                recorder = McapRecorder(
                    path, self.options.robot, exclusive=True, scene=scene, start_ns=time.time_ns()
                )
                break
            except FileExistsError:
                continue
        config = {"toml": self.options.config_text, "robot": self.options.robot, "version": __version__}
        if self.options.controller_json:
            config["json"] = self.options.controller_json
        recorder.add_metadata("config", config)
        recorder.add_attachment(
            "minihumanoid.urdf", "application/xml", Path(self.options.urdf_path).read_bytes()
        )
        recorder.flush()
        self._file, self._opened_at = recorder, time.monotonic()
        self._tally = {}
        self.files.append(path)
        log.info("recording to %s", path)

    def _close(self) -> None:
        if self._file is None:
            return
        self._file.add_metadata("reconciliation", self.reconciliation())
        self._file.close()
        self._file = None

    def reconciliation(self) -> dict[str, str]:
        """What this file holds against what was published and dropped."""
        out = {
            "recorded": str(sum(t.recorded for t in self._tally.values())),
            "gaps": str(sum(t.gaps for t in self._tally.values())),
            "topics": json.dumps(
                {k: {"recorded": t.recorded, "gaps": t.gaps} for k, t in self._tally.items()}
            ),
        }
        if self.rejected:
            out["rejected"] = json.dumps(self.rejected)
        if self._file is not None and self._file.scene_rejected:  # recorded, not drawn in 3D
            out["scene_rejected"] = json.dumps(self._file.scene_rejected)
        if self._last_publisher is not None:
            for key in ("offered", "published", "dropped"):
                out[f"daemon_{key}"] = str(self._last_publisher[key])
        return out

    def _due_rotation(self) -> bool:
        o, f = self.options, self._file
        if f is None:
            return False
        too_big = o.split_size_bytes is not None and f.bytes_written >= o.split_size_bytes
        too_long = o.split_duration_s is not None and time.monotonic() - self._opened_at >= o.split_duration_s
        return too_big or too_long

    # ---- messages -----------------------------------------------------------------------
    @staticmethod
    def unpack(sample) -> tuple[str, bytes, bytes | None]:
        """(key, payload, attachment) of a Zenoh sample."""
        attachment = sample.attachment
        return (
            str(sample.key_expr),
            sample.payload.to_bytes(),
            None if attachment is None else attachment.to_bytes(),
        )

    def _reject(self, topic: str, reason: str) -> None:
        """Count a message not recorded; one warning a second at most, with the counts."""
        name = f"{topic}: {reason}"
        self.rejected[name] = self.rejected.get(name, 0) + 1
        now = time.monotonic()
        if now - self._rejection_logged >= REJECTION_LOG_INTERVAL_S:
            self._rejection_logged = now
            log.warning("messages not recorded (malformed or hostile): %s", json.dumps(self.rejected))

    def write(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """Record one sample: a telemetry topic's message that decodes as its schema, within
        MAX_MESSAGE_BYTES; anything else is counted (``rejected``) and skipped, so nothing a
        publisher sends stops the recorder or enters its file."""
        topic = key[self._prefix_len :]
        if self._file is None:
            return
        if topic not in TOPICS:
            if key.startswith(self._topic_root):  # (one count for them all: names are the sender's)
                self._reject("(unknown topics)", "not a telemetry topic")
            return
        try:
            message = self._decoder.decode(topic, payload)
        except TelemetryRejected as exc:
            self._reject(topic, str(exc))
            return
        if attachment is not None and len(attachment) == ATTACHMENT.size:
            sequence, log_time_ns = ATTACHMENT.unpack(attachment)
        else:
            sequence, log_time_ns = 0, time.time_ns()
        tally = self._tally.setdefault(topic, TopicTally())
        if tally.last_sequence and sequence > tally.last_sequence + 1:
            tally.gaps += sequence - tally.last_sequence - 1
        tally.last_sequence = max(tally.last_sequence, sequence)
        tally.recorded += 1
        # re-encoded from the decoded message: exactly the schema's fields (a publisher's
        # extra keys are not carried into the file); the daemon's own bytes come out the same
        self._file.write_encoded(topic, self._encoder.encode(message), log_time_ns, sequence, message)
        if topic == "publisher":
            self._last_publisher = msgspec.structs.asdict(message)

    def run(self, should_stop, duration_s: float | None = None) -> list[Path]:
        """Record until ``should_stop()`` (or ``duration_s``); returns the files written."""
        o = self.options
        o.out_dir.mkdir(parents=True, exist_ok=True)
        self.salvage_unfinished()
        session = open_session((), o.connect, o.zenoh_config or None)
        # samples wait in Zenoh's own channel, pulled by this thread: no Python callback on
        # Zenoh's threads (a callback that needs the GIL while this thread undeclares the
        # subscriber deadlocks: eclipse-zenoh/zenoh-python#434)
        subscriber = session.declare_subscriber(
            telemetry_key(o.key_prefix, o.robot, "**"), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)
        )
        started = time.monotonic()
        last_flush = started
        try:
            self._open()
            while not should_stop() and (duration_s is None or time.monotonic() - started < duration_s):
                sample = subscriber.try_recv()
                if sample is None:
                    time.sleep(IDLE_SLEEP_S)
                else:
                    self.write(*self.unpack(sample))
                now = time.monotonic()
                if now - last_flush >= FLUSH_INTERVAL_S:
                    self._file.flush()
                    last_flush = now
                if self._due_rotation():
                    self._close()
                    self._open()
        finally:
            while (sample := subscriber.try_recv()) is not None:  # what already arrived is recorded
                self.write(*self.unpack(sample))
            subscriber.undeclare()
            close_session(session)
            self._close()
        return list(self.files)
