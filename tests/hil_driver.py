"""Run a plan of processes and actions inside a loopback-only network namespace and print
what happened as JSON (used by test_daemon.py through ``runtime.netns``).

A plan is a JSON list of steps::

    ["start", NAME, [ARGV...]]        start a process (stdout/stderr captured)
    ["sleep", SECONDS]
    ["signal", NAME, "SIGKILL"]        send a signal
    ["wait", NAME, TIMEOUT_S]          wait for it to exit
    ["put", KEY, PAYLOAD_STR, ENDPOINT]  one Zenoh put (a command)
    ["mark", LABEL]                    record the wall clock (time.time_ns) under LABEL
    ["alive", KEY, ENDPOINT, LABEL]    how many liveliness tokens match KEY, under LABEL

The output holds each process's exit code and output, and the marks.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time


def main() -> int:
    plan = json.loads(sys.argv[1])
    procs: dict[str, subprocess.Popen] = {}
    marks: dict[str, int] = {}
    results: dict[str, dict] = {}
    try:
        for step in plan:
            kind = step[0]
            if kind == "start":
                procs[step[1]] = subprocess.Popen(
                    step[2], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
                )
            elif kind == "sleep":
                time.sleep(step[1])
            elif kind == "signal":
                procs[step[1]].send_signal(getattr(signal, step[2]))
            elif kind == "wait":
                proc = procs[step[1]]
                try:
                    out, err = proc.communicate(timeout=step[2])
                except subprocess.TimeoutExpired:
                    proc.kill()
                    out, err = proc.communicate()
                    err += f"\n[hil_driver: killed after {step[2]} s]"
                results[step[1]] = {"rc": proc.returncode, "stdout": out, "stderr": err}
            elif kind == "put":
                from minihumanoid.runtime.zenoh_link import open_session

                session = open_session((), [step[3]])
                time.sleep(0.5)  # the session reaches the daemon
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
                time.sleep(0.5)
                replies = list(session.liveliness().get(step[1], timeout=2.0))
                marks[step[3]] = sum(1 for reply in replies if reply.ok is not None)
                session.close()
            else:
                raise ValueError(f"unknown step {kind!r}")
    finally:
        for name, proc in procs.items():
            if name not in results:
                proc.kill()
                out, err = proc.communicate()
                results[name] = {
                    "rc": proc.returncode,
                    "stdout": out,
                    "stderr": err + "\n[hil_driver: killed]",
                }
    print(json.dumps({"processes": results, "marks": marks}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
