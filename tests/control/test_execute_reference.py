"""``benchmarks/execute.py``'s peer, the execution loop before its setpoints were computed at
once, as the reference of ``SimArm.execute``: the same planned moves end in the same joints,
velocities, tracking error and contact, bit for bit (no timing here)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "execute.py"


@pytest.fixture(scope="module")
def bench():
    """The benchmark script imported as a module (it is not part of the package)."""
    spec = importlib.util.spec_from_file_location("benchmarks_execute", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_execute_ends_where_the_per_step_loop_ends(bench, arm):
    moves = bench._moves(arm, 3, seed=1)
    for q0, trajectory in moves:
        arm.reset(q0)
        ex = arm.execute(trajectory)
        qd = arm.world.data.qvel[arm._dadr].copy()
        arm.reset(q0)
        q_peer, err, contact = bench.per_step_execute(arm, trajectory)
        assert np.array_equal(ex.joints, q_peer)
        assert (ex.tracking_error, ex.contact) == (err, contact)
        assert np.array_equal(qd, arm.world.data.qvel[arm._dadr])
        assert np.abs(ex.joints - trajectory.q[-1]).max() < 1e-3  # and it tracked the plan


def test_the_benchmark_runs(bench, capsys):
    assert bench.main(["--moves", "2", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "| execute |" in out and "bit for bit" in out
