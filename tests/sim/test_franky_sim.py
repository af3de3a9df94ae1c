"""The Franka protocol for real: franky (libfranka) against franky-sim on loopback, and its teardown.

The fast variant of ``dvs demo --robot franka-sim`` (which .ci/run runs in full): the simulator starts,
franky reads and moves the arm through the safety layer, ``dvs collect --robot franka-sim --camera sim``
writes a dataset with timestamps, and the simulator process is gone afterwards, also after an error.
"""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from durablevs.cli.main import main
from durablevs.core.errors import DVSError
from durablevs.io.dataset import load_dataset

pytestmark = [
    pytest.mark.sim,
    pytest.mark.skipif(
        importlib.util.find_spec("franky") is None or importlib.util.find_spec("franky_sim") is None,
        reason="franky-control and franky-sim are not installed (pip install -e '.[dev]')",
    ),
]


def franky_sim_children(parent: int | None = None) -> list[int]:
    """Process ids of franky-sim servers whose parent is ``parent`` (default: this process)."""
    me, out = parent or os.getpid(), []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read()
        except OSError:
            continue
        if ppid == me and b"franky_sim" in cmd:
            out.append(int(pid))
    return out


def test_franky_reads_and_moves_the_simulated_arm_through_the_safety_layer():
    from durablevs.experiments.franka_sim_demo import port_closed
    from durablevs.hardware.franka import FrankaDriver
    from durablevs.hardware.safety import SafeRobot, SafetyLimits
    from durablevs.sim.franky_sim import FrankySim

    sim = FrankySim()
    with sim:
        assert sim.host.startswith("127.") and not sim.gone
        driver = FrankaDriver(sim.host, realtime=False)
        robot = SafeRobot(driver, SafetyLimits(max_step=0.3, speed_scale=0.8, settle_s=0.2, rest_tol=5e-5,
                                               rest_dt=0.1, rest_readings=4))
        q0 = robot.read_joints()
        np.testing.assert_allclose(q0, [0, 0, 0, -1.57, 0, 1.57, 0.785], atol=1e-3)  # franky-sim's start pose
        target = q0 + np.array([0.1, -0.1, 0.1, 0.1, -0.1, 0.1, -0.2])
        robot.command_joints(target)
        err = np.abs(robot.read_joints() - target)
        # every joint within 1e-3 rad of the asked one: franky-sim's wrist mostly stops ~1.8 mrad off, and the
        # Franka adapter's read-back corrections (docs/hardware.md) re-command the residual
        assert err.max() <= 1e-3 and robot.readback_error <= 1e-3, err
        assert robot.corrections == 3 and robot.corrected <= 3 and robot.commands <= 1 + 2 * robot.corrected
        p = driver.flange_position(target)
        assert 0.3 < p[0] < 0.8 and abs(p[1]) < 0.2 and 0.3 < p[2] < 0.9  # in front of the base, above it
        with pytest.raises(DVSError, match="more than max_step"):
            robot.command_joints(target + 0.5)
        np.testing.assert_allclose(robot.read_joints(), target, atol=3e-3)  # nothing moved
        driver.close()
    assert sim.gone and port_closed(sim.host)

    with pytest.raises(KeyboardInterrupt):  # Ctrl-C (or any error) inside the block still stops the server
        with FrankySim() as sim2:
            raise KeyboardInterrupt
    assert sim2.gone and franky_sim_children() == []


def test_dvs_collect_robot_franka_sim_writes_samples_with_timestamps(tmp_path, capsys):
    out = tmp_path / "train.npz"
    rc = main(["collect", "--robot", "franka-sim", "--camera", "sim", "--samples", "3", "--spread", "0.1",
               "--max-step", "0.3", "--settle", "0.3", "--yes", "--quiet", "--out", str(out), "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert info["samples"] == 3 and info["joints"] == 7 and info["observed_fraction"] > 0.3
    ds = load_dataset(str(out))
    ts = ds.extra["timestamps"]
    assert ts.shape == (3, 1 + ds.pixels.shape[1]) and np.all(np.diff(ts[:, 0]) > 0)
    assert np.abs(ds.joints - [0, 0, 0, -1.57, 0, 1.57, 0.785]).max() <= 0.1 + 3e-3
    assert franky_sim_children() == []


def test_robot_options_are_checked_before_anything_starts(tmp_path, capsys):
    out = str(tmp_path / "x.npz")
    for argv, words in (
        (["--robot", "franka-sim", "--camera", "opencv:0"], "--camera sim goes with --robot franka-sim"),
        (["--robot", "kuka://1.2.3.4", "--camera", "opencv:0"], "scheme 'kuka' is unknown"),
        (["--robot", "ur://10.0.0.2", "--camera", "usb0"], "--camera must be opencv:DEVICE"),
        (["--robot", "franka-sim", "--camera", "sim", "--speed", "2"], "--speed must be in (0, 1]"),
        (["--robot", "franka-sim", "--camera", "sim", "--workspace", "1,2"], "--workspace must be six numbers"),
    ):
        assert main(["collect", *argv, "--out", out]) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1
    assert main(["servo", "--robot", "franka-sim", "--camera", "sim", "--model", "nope.json", "--target", "t.npz"]) == 2
    assert "--model nope.json: no such file" in capsys.readouterr().err
    assert franky_sim_children() == []


def test_ctrl_c_during_dvs_collect_stops_the_robot_and_the_simulator(tmp_path):
    out = tmp_path / "never.npz"
    p = subprocess.Popen([sys.executable, "-m", "durablevs.cli", "collect", "--robot", "franka-sim", "--camera", "sim",
                          "--samples", "50", "--yes", "--quiet", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t_end, sims = time.monotonic() + 90, []
    while not sims and time.monotonic() < t_end and p.poll() is None:
        time.sleep(0.2)
        sims = franky_sim_children(p.pid)
    assert sims, "dvs collect did not start franky-sim"
    time.sleep(4.0)  # connected and moving by now
    p.send_signal(signal.SIGINT)
    rc = p.wait(60)
    err = p.stderr.read()
    assert rc == 130 and "interrupted" in err, err
    assert not os.path.exists(f"/proc/{sims[0]}") and not out.exists()
