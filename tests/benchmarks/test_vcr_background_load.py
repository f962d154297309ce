"""``benchmarks/vcr.py``'s background load: its processes start, keep a core busy, and are gone
once the ``with`` block ends, normally or through an exception (no timing of VCR here)."""

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

VCR_SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "vcr.py"

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads CPU time from Linux /proc")


@pytest.fixture(scope="module")
def vcr():
    """The benchmark script imported as a module (it is not part of the package)."""
    spec = importlib.util.spec_from_file_location("benchmarks_vcr", VCR_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has ended: no /proc entry (reaped), or a zombie (``Z``, not reaped
    yet by whoever adopted it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def _wait_for_cpu(vcr, load, seconds: float, timeout: float = 30.0) -> list[float]:
    """Poll until every process of ``load`` has used ``seconds`` of CPU time; their CPU times."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        used = load.cpu_seconds()
        if all(u is not None and u >= seconds for u in used):
            return used
        time.sleep(0.1)
    pytest.fail(f"background processes used only {load.cpu_seconds()} CPU-s in {timeout} s")


def test_processes_run_busy_and_are_gone_after_the_block(vcr):
    with vcr.BackgroundLoad(processes=2, threads=1, limit_s=60.0) as load:
        pids = [c.pid for c in load.children]
        assert len(pids) == 2 and load.running()
        first = _wait_for_cpu(vcr, load, 0.0)
        later = _wait_for_cpu(vcr, load, max(first) + 0.5)  # CPU time grows: they spin, not sleep
        assert all(b > a for a, b in zip(first, later, strict=True))
    assert load.children == [] and not load.running()
    assert all(_gone(pid) for pid in pids)
    assert os.getpid() not in pids


def test_processes_are_gone_after_an_exception_in_the_block(vcr):
    with pytest.raises(RuntimeError, match="inside"), vcr.BackgroundLoad(1, 1, 60.0) as load:
        pids = [c.pid for c in load.children]
        assert load.running()
        raise RuntimeError("inside the block")
    assert all(_gone(pid) for pid in pids)


def test_a_process_stops_by_itself_after_its_limit(vcr):
    load = vcr.BackgroundLoad(1, 1, limit_s=1.0)
    load.start()
    try:
        child = load.children[0]
        child.wait(timeout=30.0)  # raises TimeoutExpired if the limit did not stop it
        assert child.returncode == 0
    finally:
        load.stop()


def test_processes_exit_when_the_script_is_killed(tmp_path):
    """SIGKILL leaves no ``finally`` to run: the processes notice their parent is gone."""
    script = tmp_path / "killed.py"
    script.write_text(
        "import importlib.util, os, signal, sys\n"
        f"spec = importlib.util.spec_from_file_location('vcr_killed', {str(VCR_SCRIPT)!r})\n"
        "vcr = importlib.util.module_from_spec(spec); sys.modules['vcr_killed'] = vcr\n"
        "spec.loader.exec_module(vcr)\n"
        "load = vcr.BackgroundLoad(1, 1, 60.0); load.start()\n"
        "print(load.children[0].pid, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode == -9, run.stderr
    pid = int(run.stdout.split()[0])
    deadline = time.monotonic() + 30.0
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _gone(pid)


def test_bad_arguments_are_refused(vcr):
    with pytest.raises(ValueError, match="processes"):
        vcr.BackgroundLoad(0, 1, 10.0)
