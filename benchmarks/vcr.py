"""Throughput of virtual camera rotation (VCR) against its peers, measured side by side.

Measures images/s of :meth:`exdof.DualFisheye.rotate` on 2x128x128 RGB float32 dual-fisheye
images (``(B, 3, 128, 256)``), batch 1 and 64, every image with its own rotation, next to:

- ``exdof warp (precomputed)``: :meth:`DualFisheye.warp` through a warp computed once;
- ``torch grid_sample, one precomputed grid``: the floor of any sampling VCR (the peer that
  the ratio column is relative to);
- ``cv2.remap, precomputed maps``: OpenCV remapping one image at a time with float32 maps
  precomputed from the exdof grids (the practical floor of classic remapping), and the same
  with OpenCV's fixed-point maps (``cv2.convertMaps`` to ``CV_16SC2``);
- ``pyequilib equi2equi``: rotation of an equirectangular image of the same pixel count
  (3x128x256), every image with its own rotation.

With ``--load N`` the script then measures again under contention: it starts ``N`` background
torch processes (``--load-threads`` threads each, a matmul and conv loop, as when loader
workers, an evaluation and a training share the machine), times ``rotate`` and the grid_sample
floor on the CPU while they keep the cores busy, prints those rows as a second table with the
ratio to the floor measured under the same load, and always stops the processes (on normal
exit, on an exception, on Ctrl-C or SIGTERM; each also exits by itself when the script is gone
or after ``--load-limit-s``).

On CUDA (when present) the three torch rows run on the GPU too. Every number is the median of
``--repeats`` timed samples after a warm-up, with the interquartile range, because the machines
this runs on are noisy; the methods are timed in interleaved rounds so slow drift in the
machine's speed hits all of them alike.

Run ``python benchmarks/vcr.py`` (``--help`` for options); ``--markdown`` prints the table in
Markdown, as recorded in ``docs/benchmarks.md``; ``--load 2`` adds the contended rows.
"""

from __future__ import annotations

import argparse
import atexit
import math
import os
import platform
import select
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import FrameType, TracebackType

import numpy as np
import torch
import torch.nn.functional as F

import exdof

#: Lens size H: images are (B, 3, H, 2H).
SIZE = 128
CHANNELS = 3
BATCHES = (1, 64)
#: The target alone: rotate at batch 64 on the CPU at least this fraction of the grid_sample peer.
TARGET_RATIO = 0.5
#: The target with the cores busy (``--load``): the same fraction of the peer under the same load.
CONTENDED_TARGET_RATIO = 0.2
TARGET_BATCH = 64
#: The device label of the rows measured under background load (CPU).
LOADED = "cpu, loaded"

ROTATE = "exdof rotate"
WARP = "exdof warp (precomputed)"
PEER = "torch grid_sample, one precomputed grid"
REMAP = "cv2.remap, precomputed maps"
REMAP_FIXED = "cv2.remap, fixed-point maps"
EQUILIB = "pyequilib equi2equi"


@dataclass
class Case:
    """One method at one batch size on one device: a callable to time, or why there is none."""

    device: str
    method: str
    batch: int
    fn: Callable[[], object] | None
    sync: Callable[[], None] | None = None
    error: str | None = None
    inner: int = 1
    samples: list[float] = field(default_factory=list)  # images/s of each timed sample

    def run(self) -> None:
        """One call of the method (then waits for the device, if it is asynchronous)."""
        assert self.fn is not None
        self.fn()
        if self.sync is not None:
            self.sync()


@dataclass(frozen=True)
class Row:
    """One line of the results table."""

    device: str
    method: str
    batch: int
    median: float | None  # images/s
    q1: float | None
    q3: float | None
    ratio: float | None  # median images/s over the peer's, same device and batch
    error: str | None = None


def quartiles(values: list[float]) -> tuple[float, float, float]:
    """First quartile, median and third quartile of ``values`` (at least one)."""
    if len(values) == 1:
        return values[0], values[0], values[0]
    q1, med, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return q1, med, q3


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo``, or :func:`platform.processor` elsewhere."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(module_name: str) -> str:
    """A module's ``__version__``, or why it has none."""
    try:
        module = __import__(module_name)
    except Exception as exc:
        return f"not importable ({type(exc).__name__})"
    return str(getattr(module, "__version__", "unknown"))


def machine_info(threads: int, devices: list[str]) -> list[str]:
    """Lines describing the machine and the software measured."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    lines = [
        f"python {platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}, "
        f"opencv {_version('cv2')}, pyequilib {_version('equilib')}, exdof {_version('exdof')}",
        f"CPU: {cpu_model()}; {usable if usable is not None else '?'} usable cores; "
        f"torch threads {torch.get_num_threads()} (asked {threads})",
    ]
    if "cuda" in devices:
        lines.append(f"CUDA: {torch.cuda.get_device_name(0)}, torch CUDA {torch.version.cuda}")
    return lines


#: The program each background process runs: argv is (threads, limit in seconds). It keeps its
#: threads busy with float32 matmuls and convolutions, prints ``ready`` once warm, and exits by
#: itself when its parent is gone (it polls ``os.getppid``) or after the limit.
LOAD_PROGRAM = """
import os, sys, time
import torch
threads, limit = int(sys.argv[1]), float(sys.argv[2])
parent, deadline = os.getppid(), time.monotonic() + limit
torch.set_num_threads(threads)
a, b = torch.rand(384, 384), torch.rand(384, 384) / 384.0
x, w = torch.rand(8, 16, 64, 64), torch.rand(16, 16, 3, 3) / 144.0
torch.conv2d(x, w, padding=1), a @ b
print("ready", flush=True)
with torch.no_grad():
    while time.monotonic() < deadline and os.getppid() == parent:
        a = a @ b + 0.5
        torch.conv2d(x, w, padding=1)
"""
LOAD_WORK = "a 384x384 float32 matmul and a 16->16 3x3 conv on (8, 16, 64, 64), in a loop"


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` in seconds (Linux ``/proc``), or None."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class BackgroundLoad:
    """``processes`` background torch processes of ``threads`` threads each keeping the cores busy.

    Use as a context manager: entering starts them and waits until each is warm (``ready``);
    leaving stops them, however the block ends. They are also stopped at interpreter exit
    (:mod:`atexit`) and on SIGTERM (turned into :class:`SystemExit` while the load runs); Ctrl-C
    reaches them through the terminal's process group and raises KeyboardInterrupt here, which
    leaves the block. Each process also exits by itself once this one is gone, or after
    ``limit_s`` seconds, so none outlives the script even if it is killed with SIGKILL.
    """

    def __init__(self, processes: int, threads: int, limit_s: float, ready_timeout_s: float = 120.0) -> None:
        if processes < 1 or threads < 1 or limit_s <= 0:
            raise ValueError(f"need processes >= 1, threads >= 1, limit_s > 0; got {processes}, {threads}, {limit_s}")
        self.processes, self.threads, self.limit_s = processes, threads, limit_s
        self.ready_timeout_s = ready_timeout_s
        self.children: list[subprocess.Popen[str]] = []
        self._old_sigterm: object = None
        self._sigterm_set = False

    def describe(self) -> str:
        """One line saying what the load is."""
        return (
            f"{self.processes} background torch process(es) of {self.threads} thread(s) each, "
            f"running {LOAD_WORK} (each stops after {self.limit_s:g} s at most)"
        )

    def cpu_seconds(self) -> list[float | None]:
        """CPU seconds used so far by each background process (None where unknown)."""
        return [process_cpu_seconds(c.pid) for c in self.children]

    def running(self) -> bool:
        """Whether every background process is still running."""
        return bool(self.children) and all(c.poll() is None for c in self.children)

    def start(self) -> None:
        """Start the processes and wait until each has printed ``ready``; stops them on failure."""
        atexit.register(self.stop)
        if _in_main_thread() and not self._sigterm_set:
            self._old_sigterm = signal.signal(signal.SIGTERM, _raise_system_exit)
            self._sigterm_set = True
        try:
            for _ in range(self.processes):
                self.children.append(
                    subprocess.Popen(
                        [sys.executable, "-c", LOAD_PROGRAM, str(self.threads), str(self.limit_s)],
                        stdin=subprocess.DEVNULL,
                        stdout=subprocess.PIPE,
                        stderr=subprocess.PIPE,
                        text=True,
                    )
                )
            for child in self.children:
                self._wait_ready(child)
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self, child: subprocess.Popen[str]) -> None:
        """Block until ``child`` prints ``ready``; RuntimeError if it exits or is too slow."""
        assert child.stdout is not None
        ready, _, _ = select.select([child.stdout], [], [], self.ready_timeout_s)
        line = child.stdout.readline() if ready else ""
        if line.strip() != "ready":
            child.kill()
            _, err = child.communicate()
            raise RuntimeError(f"background load process {child.pid} did not start: {err.strip()[-500:]}")

    def stop(self) -> None:
        """Terminate every process (kill those that do not exit within 5 s) and reap them."""
        for child in self.children:
            if child.poll() is None:
                child.terminate()
        for child in self.children:
            try:
                child.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            for stream in (child.stdout, child.stderr):
                if stream is not None:
                    stream.close()
        self.children = []
        atexit.unregister(self.stop)
        if self._sigterm_set and _in_main_thread():
            signal.signal(signal.SIGTERM, self._old_sigterm)  # type: ignore[arg-type]
            self._sigterm_set = False

    def __enter__(self) -> BackgroundLoad:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def _in_main_thread() -> bool:
    """Whether this is the main thread (the only one that may set signal handlers)."""
    return threading.current_thread() is threading.main_thread()


def _raise_system_exit(signum: int, frame: FrameType | None) -> None:
    """SIGTERM handler while a load runs: leave through ``finally`` blocks, which stop it."""
    raise SystemExit(128 + signum)


def _grid_to_maps(grid: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """A ``grid_sample`` grid ``(H, W, 2)`` (``align_corners=False``) -> OpenCV float32 pixel maps."""
    H, W = grid.shape[:2]
    g = grid.detach().to("cpu", torch.float64).numpy()
    map_x = ((g[..., 0] + 1.0) * W / 2.0 - 0.5).astype(np.float32)
    map_y = ((g[..., 1] + 1.0) * H / 2.0 - 0.5).astype(np.float32)
    return map_x, map_y


def _rotations_to_rpy(R: torch.Tensor) -> list[dict[str, float]]:
    """Rotations ``(B, 3, 3)`` -> pyequilib's list of ``{"roll", "pitch", "yaw"}`` in radians."""
    rpy = exdof.matrix_to_rpy(R.to(torch.float64)).tolist()
    return [{"roll": r, "pitch": p, "yaw": y} for r, p, y in rpy]


def torch_cases(device: str, batch: int, R: torch.Tensor, images: torch.Tensor) -> list[Case]:
    """The exdof rows and the grid_sample peer on ``device``."""
    dev = torch.device(device)
    cam = exdof.DualFisheye(SIZE)
    imgs = images.to(dev)
    Rb = R.to(dev)
    w = cam.rotation_warp(Rb, device=dev)
    grid1 = w.grid[:1].contiguous()  # one grid of the same size, expanded over the batch
    sync = torch.cuda.synchronize if dev.type == "cuda" else None

    def rotate() -> torch.Tensor:
        return cam.rotate(imgs, Rb)  # type: ignore[return-value]

    def warp() -> torch.Tensor:
        return cam.warp(imgs, w)  # type: ignore[return-value]

    def peer() -> torch.Tensor:
        grid = grid1.expand(batch, -1, -1, -1)
        return F.grid_sample(imgs, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    return [
        Case(device, ROTATE, batch, rotate, sync),
        Case(device, WARP, batch, warp, sync),
        Case(device, PEER, batch, peer, sync),
    ]


def cv2_cases(batch: int, R: torch.Tensor, images: torch.Tensor) -> list[Case]:
    """``cv2.remap`` one image at a time, with one pair of maps per image precomputed from the
    exdof grid of its rotation (float32 maps, and OpenCV's fixed-point ones)."""
    try:
        import cv2
    except Exception as exc:
        msg = f"{type(exc).__name__}: {exc}"
        return [Case("cpu", m, batch, None, error=msg) for m in (REMAP, REMAP_FIXED)]
    cam = exdof.DualFisheye(SIZE)
    grids = cam.rotation_warp(R).grid
    maps = [_grid_to_maps(grids[i]) for i in range(batch)]
    fixed = [cv2.convertMaps(mx, my, cv2.CV_16SC2) for mx, my in maps]
    arrays = [np.ascontiguousarray(images[i].permute(1, 2, 0).numpy()) for i in range(batch)]

    def remap() -> list[np.ndarray]:
        return [
            cv2.remap(a, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            for a, (mx, my) in zip(arrays, maps, strict=True)
        ]

    def remap_fixed() -> list[np.ndarray]:
        return [
            cv2.remap(a, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            for a, (m1, m2) in zip(arrays, fixed, strict=True)
        ]

    return [Case("cpu", REMAP, batch, remap), Case("cpu", REMAP_FIXED, batch, remap_fixed)]


def equilib_case(batch: int, R: torch.Tensor) -> Case:
    """pyequilib ``equi2equi`` on a ``(B, 3, 128, 256)`` equirectangular batch, one rotation
    per image; if pyequilib is missing or fails, the row carries the error instead."""
    try:
        from equilib import equi2equi

        gen = torch.Generator().manual_seed(1)
        equi = torch.rand(batch, CHANNELS, SIZE, 2 * SIZE, generator=gen)
        rots = _rotations_to_rpy(R)

        def run() -> torch.Tensor:
            return equi2equi(src=equi, rots=rots, mode="bilinear")

        out = run()  # fail here, not inside the timing loop
        if tuple(out.shape) != tuple(equi.shape):
            raise RuntimeError(f"unexpected output shape {tuple(out.shape)}")
    except Exception as exc:
        return Case("cpu", EQUILIB, batch, None, error=f"{type(exc).__name__}: {exc}")
    return Case("cpu", EQUILIB, batch, run)


def calibrate(case: Case, min_sample_s: float, warmup: int) -> None:
    """Warm up ``case`` and choose its calls per sample so that a sample lasts ``min_sample_s``."""
    for _ in range(warmup):
        case.run()
    t0 = time.perf_counter()
    case.run()
    one = max(time.perf_counter() - t0, 1e-6)
    case.inner = max(1, math.ceil(min_sample_s / one))


def measure(cases: list[Case], repeats: int, min_sample_s: float, warmup: int) -> None:
    """Time every runnable case ``repeats`` times, in interleaved rounds (one sample of each
    case per round), recording images/s per sample."""
    live = [c for c in cases if c.fn is not None]
    for case in live:
        calibrate(case, min_sample_s, warmup)
    for _ in range(repeats):
        for case in live:
            t0 = time.perf_counter()
            for _ in range(case.inner):
                case.run()
            dt = time.perf_counter() - t0
            case.samples.append(case.batch * case.inner / dt)


def summarise(cases: list[Case]) -> list[Row]:
    """Median, quartiles and ratio to the peer (same device and batch) of every case."""
    peers: dict[tuple[str, int], float] = {}
    for c in cases:
        if c.method == PEER and c.samples:
            peers[(c.device, c.batch)] = quartiles(c.samples)[1]
    rows = []
    for c in cases:
        if not c.samples:
            rows.append(Row(c.device, c.method, c.batch, None, None, None, None, c.error or "not run"))
            continue
        q1, med, q3 = quartiles(c.samples)
        peer = peers.get((c.device, c.batch))
        rows.append(Row(c.device, c.method, c.batch, med, q1, q3, med / peer if peer else None))
    return rows


def _fmt_rate(x: float | None) -> str:
    return "-" if x is None else f"{x:,.0f}"


def _cells(row: Row) -> list[str]:
    if row.error is not None:
        return [row.device, row.method, str(row.batch), f"error: {row.error}", "-", "-"]
    iqr = f"{_fmt_rate(row.q1)} - {_fmt_rate(row.q3)}"
    ratio = "-" if row.ratio is None else f"{row.ratio:.3f}x"
    return [row.device, row.method, str(row.batch), _fmt_rate(row.median), iqr, ratio]


HEADER = ["device", "method", "batch", "images/s (median)", "IQR (images/s)", "ratio to grid_sample peer"]


def format_table(rows: list[Row], markdown: bool) -> str:
    """The results as an aligned text table or a Markdown table."""
    body = [_cells(r) for r in rows]
    if markdown:
        lines = ["| " + " | ".join(HEADER) + " |", "|" + "|".join(["---", "---", "---:", "---:", "---:", "---:"]) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
        return "\n".join(lines)
    widths = [max(len(h), *(len(cells[i]) for cells in body)) for i, h in enumerate(HEADER)]
    right = {2, 3, 4, 5}

    def line(cells: list[str]) -> str:
        padded = (c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
        return "  ".join(padded).rstrip()

    return "\n".join([line(HEADER), line(["-" * w for w in widths]), *(line(c) for c in body)])


def paired_ratio(cases: list[Case], device: str, batch: int) -> tuple[float, float, float] | None:
    """Quartiles of the per-round ratio rotate / peer (both timed in the same round)."""
    by = {c.method: c for c in cases if c.device == device and c.batch == batch}
    rot, peer = by.get(ROTATE), by.get(PEER)
    if rot is None or peer is None or not rot.samples or len(rot.samples) != len(peer.samples):
        return None
    return quartiles([a / b for a, b in zip(rot.samples, peer.samples, strict=True)])


def verdict(
    rows: list[Row], cases: list[Case], device: str = "cpu", target: float = TARGET_RATIO, batch: int = TARGET_BATCH
) -> tuple[bool, str]:
    """PASS/FAIL line: rotate at ``batch`` on ``device`` >= ``target`` x the grid_sample peer on the
    same device (``"cpu"`` alone, :data:`LOADED` under the background load) in the same run."""
    row = next((r for r in rows if r.device == device and r.method == ROTATE and r.batch == batch), None)
    where = "CPU" if device == "cpu" else "CPU with the cores busy"
    peer = "grid_sample" if device == "cpu" else "grid_sample under the same load"
    what = f"rotate at batch {batch} on {where} >= {target}x {peer}"
    if row is None or row.ratio is None:
        return False, f"FAIL: {what}: not measured"
    ok = row.ratio >= target
    text = f"{'PASS' if ok else 'FAIL'}: {what}: measured {row.ratio:.3f}x (ratio of medians)"
    paired = paired_ratio(cases, device, batch)
    if paired is not None:
        text += f"; per-round ratio median {paired[1]:.3f}x, IQR {paired[0]:.3f}-{paired[2]:.3f}x"
    return ok, text


def batch_ratios(rows: list[Row], batch: int) -> str:
    """The line reporting rotate / peer at ``batch`` (no target) on every CPU row set measured."""
    parts = [
        f"{'alone' if r.device == 'cpu' else 'cores busy'} {r.ratio:.3f}x"
        for r in rows
        if r.method == ROTATE and r.batch == batch and r.device in ("cpu", LOADED) and r.ratio is not None
    ]
    return f"rotate at batch {batch} on CPU / grid_sample (reported, no target): " + (
        ", ".join(parts) or "not measured"
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--threads", type=int, default=2, help="CPU threads for torch and OpenCV (default 2)")
    p.add_argument("--repeats", type=int, default=15, help="timed samples per method (default 15)")
    p.add_argument(
        "--device",
        choices=("cpu", "cuda", "all"),
        default="all",
        help="where to run the torch rows: cpu, cuda, or all available (default)",
    )
    p.add_argument("--markdown", action="store_true", help="print the table in Markdown")
    p.add_argument(
        "--min-sample-ms", type=float, default=50.0, help="least duration of one timed sample, ms (default 50)"
    )
    p.add_argument("--warmup", type=int, default=3, help="untimed calls per method before timing (default 3)")
    p.add_argument(
        "--load",
        type=int,
        default=0,
        metavar="N",
        help="after the quiet table, measure rotate and the grid_sample floor on the CPU again while\n"
        "N background torch processes keep the cores busy (default 0: quiet table only;\n"
        "2 is the contended case of the targets)",
    )
    p.add_argument("--load-threads", type=int, default=2, help="torch threads of each background process (default 2)")
    p.add_argument(
        "--load-limit-s",
        type=float,
        default=600.0,
        help="each background process exits by itself after this many seconds (default 600)",
    )
    args = p.parse_args(argv)
    if args.threads < 1 or args.repeats < 1 or args.min_sample_ms <= 0 or args.warmup < 0:
        p.error("--threads and --repeats must be >= 1, --min-sample-ms > 0, --warmup >= 0")
    if args.load < 0 or args.load_threads < 1 or args.load_limit_s <= 0:
        p.error("--load must be >= 0, --load-threads >= 1, --load-limit-s > 0")
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: CUDA is not available")
    if args.device == "cuda" and args.load:
        p.error("--load measures the CPU rows: use --device cpu or all")
    return args


def batch_inputs() -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """``(batch, R (B, 3, 3), images (B, 3, 128, 256))`` for every batch size, the same every run."""
    gen_img = torch.Generator().manual_seed(0)
    inputs = []
    for batch in BATCHES:
        R = exdof.random_rotation(batch, generator=torch.Generator().manual_seed(batch))
        images = torch.rand(batch, CHANNELS, SIZE, 2 * SIZE, generator=gen_img)
        inputs.append((batch, R, images))
    return inputs


def measure_quiet(args: argparse.Namespace, devices: list[str]) -> list[Case]:
    """Every method on every device at every batch size, with nothing else started."""
    cases: list[Case] = []
    with torch.no_grad():
        for batch, R, images in batch_inputs():
            batch_cases: list[Case] = []
            if "cpu" in devices:
                batch_cases += torch_cases("cpu", batch, R, images)
                batch_cases += cv2_cases(batch, R, images)
                batch_cases.append(equilib_case(batch, R))
            if "cuda" in devices:
                batch_cases += torch_cases("cuda", batch, R, images)
            measure(batch_cases, args.repeats, args.min_sample_ms / 1000.0, args.warmup)
            cases += batch_cases
    return cases


def measure_loaded(args: argparse.Namespace) -> list[Case]:
    """rotate and the grid_sample peer on the CPU while ``args.load`` background processes run,
    labelled :data:`LOADED`; prints the load and the CPU time it used during the timing."""
    load = BackgroundLoad(args.load, args.load_threads, args.load_limit_s)
    cases: list[Case] = []
    with load, torch.no_grad():
        before, t0 = load.cpu_seconds(), time.perf_counter()
        for batch, R, images in batch_inputs():
            batch_cases = [c for c in torch_cases("cpu", batch, R, images) if c.method in (ROTATE, PEER)]
            for case in batch_cases:
                case.device = LOADED
            measure(batch_cases, args.repeats, args.min_sample_ms / 1000.0, args.warmup)
            cases += batch_cases
        wall, after = time.perf_counter() - t0, load.cpu_seconds()
        if not load.running():
            raise RuntimeError("a background process ended before the timing did: raise --load-limit-s")
    used = [a - b for a, b in zip(after, before, strict=True) if a is not None and b is not None]
    print(f"Under load ({LOADED!r} rows): {load.describe()}.")
    if used:
        print(f"The load used {sum(used):.1f} CPU-s in the {wall:.1f} s of timing ({sum(used) / wall:.2f} cores).")
    return cases


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the machine, the tables and the verdicts; returns 0."""
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        import cv2

        cv2.setNumThreads(args.threads)
    except Exception:
        pass
    devices = ["cpu", "cuda"] if args.device == "all" and torch.cuda.is_available() else [args.device]
    if args.device == "all" and not torch.cuda.is_available():
        devices = ["cpu"]

    print(f"VCR throughput, {CHANNELS}x{SIZE}x{2 * SIZE} float32 images (2x{SIZE}x{SIZE} RGB dual-fisheye)")
    for line in machine_info(args.threads, devices):
        print(line)
    print(
        f"median of {args.repeats} samples of >= {args.min_sample_ms:g} ms each, interleaved rounds, "
        f"after {args.warmup} warm-up calls; each image has its own rotation"
    )
    print()

    cases = measure_quiet(args, devices)
    rows = summarise(cases)
    rows.sort(key=lambda r: (r.device != "cpu", r.device, r.batch))
    print(format_table(rows, args.markdown))
    print()
    loaded_cases: list[Case] = []
    if args.load:
        loaded_cases = measure_loaded(args)
        loaded_rows = summarise(loaded_cases)
        rows += loaded_rows
        print()
        print(format_table(loaded_rows, args.markdown))
        print()
    if "cpu" in devices:
        print(verdict(rows, cases)[1])
        if args.load:
            print(verdict(rows, loaded_cases, LOADED, CONTENDED_TARGET_RATIO)[1])
        else:
            print(f"(contended target {CONTENDED_TARGET_RATIO}x not measured: run with --load 2)")
        print(batch_ratios(rows, 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
