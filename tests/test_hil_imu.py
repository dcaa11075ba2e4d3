"""The simulated IMU keeps the wall clock, as the servos answer on it: a simulator whose steps
run slow still reports a sample every control period (a run of slow steps once left the IMU
silent while its bus answered, which the daemon rightly calls the IMU's fault)."""

from __future__ import annotations

import time

import numpy as np

from minihumanoid.drivers.imu_frame import ImuAssembler
from minihumanoid.drivers.robot_driver import open_bus
from minihumanoid.runtime.bench.loop_bench import bench_config
from minihumanoid.runtime.hil import PHYSICS_STEP_S, HardwareInTheLoop

SCENARIO = """
name = "stand"
duration_s = 1.0
"""

# a step of 2 ms or more: the simulator at half real time or slower; even at twice that (a
# loaded machine) two steps a control period, so the wall-clock IMU misses none
SLOW_STEP_S = 0.002


def test_a_slow_simulator_still_reports_an_imu_sample_every_control_period(tmp_path) -> None:
    path = tmp_path / "stand.toml"
    path.write_text(SCENARIO)
    config = bench_config(125.0, False, path)
    hil = HardwareInTheLoop(config, servo_level=True)
    imu = hil.table.imu
    listener = open_bus("imu", config.buses[imu.bus])
    try:
        physics_step = hil.sim.robot.step

        def slow_step(duration_s: float) -> None:
            physics_step(duration_s)
            time.sleep(SLOW_STEP_S)

        hil.sim.robot.step = slow_step
        started = time.monotonic()
        status = hil.run(duration_s=80 * PHYSICS_STEP_S)  # 80 steps of >= 2 ms: 160 ms or more of wall time
        wall_s = time.monotonic() - started
        assembler, samples = ImuAssembler(imu.base_id), []
        while (message := listener.recv(0.0)) is not None:
            sample = assembler.feed(message.arbitration_id, bytes(message.data))
            if sample is not None:
                samples.append(sample)
    finally:
        listener.shutdown()
        hil.close()
    period_s = 1.0 / config.rate_hz
    # tied to the physics steps it sent 10 (one each 8 steps, half the periods); on the wall
    # clock one a period while it ran (its preparation, a full garbage collection of tens of
    # ms, sends none and is not part of the run), and never more than that
    assert status.wall_s >= 80 * SLOW_STEP_S
    assert len(samples) >= 0.8 * status.wall_s / period_s, (len(samples), status.wall_s, wall_s)
    assert len(samples) <= wall_s / period_s + 2, (len(samples), wall_s)
    # held on the gantry, the pelvis at rest: the specific force is gravity's reaction, up
    force = np.array([s.acceleration_m_s2 for s in samples])
    assert np.allclose(np.linalg.norm(force, axis=1), 9.81, atol=0.3), force
