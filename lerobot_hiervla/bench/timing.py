"""Timing primitives for the benchmarks: thread control, warm-up + repeated timing, statistics, peak RSS.

Everything here is model-agnostic. Latencies are wall-clock seconds from `time.perf_counter`, measured
after warm-up calls that are excluded from the statistics. Memory is the process's resident set size
(RSS), sampled by a background thread while a section runs (so the number is the peak *during* that
section, including whatever was already resident), plus the process-lifetime `ru_maxrss`.
"""

from __future__ import annotations

import gc
import math
import os
import platform
import resource
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch

_INTEROP_SET = False
_DEVICE = torch.device("cpu")


def use_device(name: str) -> torch.device:
    """Where the benchmark builds its models and times its calls ("cpu" or "cuda"). On a GPU every timed call
    is bracketed by `torch.cuda.synchronize()`, since kernels run asynchronously to the Python that queues
    them."""
    global _DEVICE
    if name not in ("cpu", "cuda"):
        raise SystemExit(f"--device {name!r}: choose cpu or cuda")
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA GPU (torch.cuda.is_available() is False); run on a "
                         "machine with one, with a CUDA build of torch, or use --device cpu")
    _DEVICE = torch.device(name)
    return _DEVICE


def bench_device() -> torch.device:
    return _DEVICE


def synchronize() -> None:
    """Wait for the GPU's queued work (a no-op on a CPU), so a timer stopped next measures it."""
    if _DEVICE.type == "cuda":
        torch.cuda.synchronize(_DEVICE)


def set_threads(n: int) -> dict:
    """Pin torch intra-op threads to `n` (and inter-op threads once per process); return what is in effect.

    Returns:
        `{"torch_num_threads": int, "torch_num_interop_threads": int}` as torch reports them afterwards.
    """
    global _INTEROP_SET
    torch.set_num_threads(int(n))
    if not _INTEROP_SET:
        try:  # may only be called once, before any inter-op parallel work
            torch.set_num_interop_threads(int(n))
        except RuntimeError:
            pass
        _INTEROP_SET = True
    return {"torch_num_threads": torch.get_num_threads(),
            "torch_num_interop_threads": torch.get_num_interop_threads()}


@dataclass
class Stats:
    """Summary of `n` timed samples (seconds)."""

    n: int
    median: float
    p90: float
    p99: float
    mean: float
    min: float
    max: float
    total: float

    def to_dict(self) -> dict:
        return asdict(self)


def percentile(xs: list[float], q: float) -> float:
    """Linear-interpolated percentile, `q` in [0, 100] (numpy's default 'linear' method)."""
    if not xs:
        raise ValueError("percentile of an empty list")
    s = sorted(xs)
    pos = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def summarize(xs: list[float]) -> Stats:
    """Median, p90, p99, mean, min, max and total of a non-empty list of durations (seconds)."""
    if not xs:
        raise ValueError("no samples")
    return Stats(n=len(xs), median=statistics.median(xs), p90=percentile(xs, 90), p99=percentile(xs, 99),
                 mean=statistics.fmean(xs), min=min(xs), max=max(xs), total=sum(xs))


def time_calls(fn: Callable[[int], object], n_iters: int, n_warmup: int = 1) -> list[float]:
    """Call `fn(i)` `n_warmup` times untimed, then `n_iters` times timed; return the timed durations (s).

    `fn` receives the call index (warm-up calls get negative indices -n_warmup..-1) so callers can feed a
    different pre-built input on every call without doing that work inside the timed region.
    """
    for i in range(-n_warmup, 0):
        fn(i)
    out = []
    for i in range(n_iters):
        synchronize()
        t0 = time.perf_counter()
        fn(i)
        synchronize()
        out.append(time.perf_counter() - t0)
    return out


def rss_mb() -> float:
    """Current resident set size of this process in MiB."""
    try:
        import psutil

        return psutil.Process(os.getpid()).memory_info().rss / 2**20
    except ImportError:  # Linux fallback
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def max_rss_mb() -> float:
    """Process-lifetime peak RSS (`ru_maxrss`, KiB on Linux) in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class PeakRSS:
    """Context manager sampling RSS every `interval_s` in a daemon thread.

    Attributes after exit: `start_mb` (RSS on entry), `peak_mb` (max sampled RSS, >= start), `delta_mb`.
    """

    def __init__(self, interval_s: float = 0.005):
        self.interval_s = interval_s
        self.start_mb = self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self):
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, rss_mb())
            self._stop.wait(self.interval_s)

    def __enter__(self) -> PeakRSS:
        gc.collect()
        if _DEVICE.type == "cuda":
            torch.cuda.reset_peak_memory_stats(_DEVICE)
        self.start_mb = self.peak_mb = rss_mb()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak_mb = max(self.peak_mb, rss_mb())
        return False

    @property
    def delta_mb(self) -> float:
        return self.peak_mb - self.start_mb

    def to_dict(self) -> dict:
        out = {"rss_start_mb": round(self.start_mb, 1), "rss_peak_mb": round(self.peak_mb, 1),
               "rss_delta_mb": round(self.delta_mb, 1)}
        if _DEVICE.type == "cuda":
            out["cuda_peak_allocated_mb"] = round(torch.cuda.max_memory_allocated(_DEVICE) / 2**20, 1)
        return out


def cpu_busy_cores(interval_s: float = 2.0) -> float | None:
    """Cores kept busy by anything on the machine over the next `interval_s` (from /proc/stat; None
    where it is unreadable). Unlike the 1-min load average it does not still count a run that just ended."""
    def sample():
        with open("/proc/stat") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        return sum(fields[:8]), idle  # user..steal; guest time is already inside user

    try:
        total0, idle0 = sample()
        time.sleep(interval_s)
        total1, idle1 = sample()
    except (OSError, ValueError, IndexError):
        return None
    if total1 <= total0:
        return None
    return round((os.cpu_count() or 1) * (1 - (idle1 - idle0) / (total1 - total0)), 2)


def machine_info() -> dict:
    """CPU model, core counts, RAM, library versions: what the docs table says it ran on."""
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "torch": torch.__version__, "cpu_count": os.cpu_count(), "cuda": torch.cuda.is_available()}
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
        model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), None)
        flags = next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), [])
        info["cpu_model"] = model
        info["amx_bf16"] = "amx_bf16" in flags
        info["avx512_bf16"] = "avx512_bf16" in flags
    except OSError:
        pass
    try:
        import psutil

        info["ram_gib"] = round(psutil.virtual_memory().total / 2**30, 1)
        info["load_avg_1m"] = round(os.getloadavg()[0], 2)
    except (ImportError, OSError):
        pass
    for mod in ("transformers", "lerobot", "diffusers"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - optional
            info[mod] = None
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def param_count(module: torch.nn.Module) -> dict:
    """Total and trainable parameter counts (millions)."""
    total = sum(p.numel() for p in module.parameters())
    train = sum(p.numel() for p in module.parameters() if p.requires_grad)
    return {"params_m": round(total / 1e6, 2), "trainable_params_m": round(train / 1e6, 2)}
