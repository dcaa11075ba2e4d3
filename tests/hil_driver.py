"""Run a plan of processes and actions inside a loopback-only network namespace and print
what happened as JSON (used by test_daemon.py through ``runtime.netns``).

A plan is a JSON list of steps::

    ["start", NAME, [ARGV...]]        start a process (stdout/stderr to files: never blocks on a pipe)
    ["sleep", SECONDS]
    ["signal", NAME, "SIGKILL"]        send a signal
    ["wait", NAME, TIMEOUT_S]          wait for it to exit
    ["put", KEY, PAYLOAD_STR, ENDPOINT]  one Zenoh put (a command)
    ["mark", LABEL]                    record the wall clock (time.time_ns) under LABEL
    ["alive", KEY, ENDPOINT, LABEL, CONNECT_S]  how many liveliness tokens match KEY, under
                                       LABEL, once connected there (up to CONNECT_S, 0.5 s)
    ["await", KEY, ENDPOINT, TIMEOUT_S]  until a sample arrives on KEY (e.g. the daemon walking)

The output holds each process's exit code and output, and the marks.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time


def main() -> int:
    plan = json.loads(sys.argv[1])
    procs: dict[str, subprocess.Popen] = {}
    outputs: dict[str, tuple] = {}  # (stdout, stderr) files: a pipe nobody reads fills and blocks its writer
    marks: dict[str, int] = {}
    results: dict[str, dict] = {}

    def finished(name: str, note: str = "") -> dict:
        out, err = (f.seek(0) or f.read() for f in outputs[name])
        return {"rc": procs[name].returncode, "stdout": out, "stderr": err + note}

    held = contextlib.ExitStack()  # the output files, closed after the JSON is printed
    try:
        for step in plan:
            kind = step[0]
            if kind == "start":
                files = tuple(held.enter_context(tempfile.TemporaryFile("w+")) for _ in range(2))  # noqa: SIM115
                outputs[step[1]] = files
                procs[step[1]] = subprocess.Popen(step[2], stdout=files[0], stderr=files[1], text=True)
            elif kind == "sleep":
                time.sleep(step[1])
            elif kind == "signal":
                procs[step[1]].send_signal(getattr(signal, step[2]))
            elif kind == "wait":
                proc, note = procs[step[1]], ""
                try:
                    proc.wait(timeout=step[2])
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    note = f"\n[hil_driver: killed after {step[2]} s]"
                results[step[1]] = finished(step[1], note)
            elif kind == "await":
                from minihumanoid.runtime.zenoh_link import open_session

                session, arrived = open_session((), [step[2]]), threading.Event()
                subscriber = session.declare_subscriber(step[1], lambda _, arrived=arrived: arrived.set())
                if not arrived.wait(step[3]):
                    raise RuntimeError(f"await {step[1]}: nothing within {step[3]} s")
                subscriber.undeclare()
                session.close()
            elif kind == "put":
                from minihumanoid.runtime.zenoh_link import open_session

                session = open_session((), [step[3]])
                # the put goes out once the session has reached the daemon: its liveliness
                # token seen (a fixed wait lost puts on a loaded machine)
                prefix, _, _ = step[1].partition("/cmd/")
                deadline = time.monotonic() + 60.0  # (a slow machine took over 20 s to start it)
                while time.monotonic() < deadline:
                    replies = session.liveliness().get(prefix + "/alive", timeout=1.0)
                    if any(reply.ok is not None for reply in replies):
                        break
                    time.sleep(0.1)
                else:
                    raise RuntimeError(f"put {step[1]}: no daemon alive at {step[3]} within 60 s")
                session.put(step[1], step[2].encode())
                time.sleep(0.2)
                session.close()
            elif kind == "mark":
                marks[step[1]] = time.time_ns()
            elif kind == "alive":
                from minihumanoid.runtime.zenoh_link import open_session

                # (a session opens whether or not anybody listens there: no exception is
                # expected, and none is hidden — a failure here fails the test)
                session = open_session((), [step[2]])
                # connected first, up to CONNECT_S (a slow machine may take seconds; a 0 read
                # before the connection would say nothing), and half a second at least
                started = time.monotonic()
                connect_s = max(float(step[4]) if len(step) > 4 else 0.5, 0.5)
                while time.monotonic() - started < connect_s:
                    if list(session.info.peers_zid()) and time.monotonic() - started >= 0.5:
                        break
                    time.sleep(0.05)
                replies = list(session.liveliness().get(step[1], timeout=2.0))
                marks[step[3]] = sum(1 for reply in replies if reply.ok is not None)
                session.close()
            else:
                raise ValueError(f"unknown step {kind!r}")
    finally:
        for name, proc in procs.items():
            if name not in results:
                proc.kill()
                proc.wait()
                results[name] = finished(name, "\n[hil_driver: killed]")
    print(json.dumps({"processes": results, "marks": marks}))
    held.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
