"""Running the real CLIs as child processes, and the ledger of wall-clock time they used.

The ledger (`<workdir>/ledger.jsonl`) gets one line per finished segment: run name, kind (`calibrate`,
`train`, `eval`, `demos`), wall seconds, the step reached, and the share of the machine's CPU time that the
hypervisor gave to other guests meanwhile (steal, from /proc/stat; absent where the kernel does not report it). While a child runs, a heartbeat file
(`<run>/segment.json`) is rewritten every few seconds; if the study is killed, the next start closes that
segment into the ledger at its last heartbeat, so resumed studies report the time actually spent.

Children die with the study (Linux parent-death signal), so a killed study leaves no trainer behind.
"""

from __future__ import annotations

import ctypes
import json
import os
import shlex
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from lerobot_hiervla.atomic_io import atomic_write_text

HEARTBEAT_S = float(os.environ.get("HIERVLA_STUDY_HEARTBEAT_S", "5"))
_PR_SET_PDEATHSIG = 1
PROC_STAT = Path("/proc/stat")
TRAINING_KINDS = ("calibrate", "train")  # the segments a run's wall-clock budget is charged for


def cpu_times(stat: Path = PROC_STAT) -> tuple[int, int] | None:
    """(all CPU time, stolen CPU time) in clock ticks since boot, summed over the machine's CPUs; None where
    /proc/stat is missing or has no steal column (not Linux, or a kernel without it)."""
    try:
        fields = stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if fields[:1] != ["cpu"] or len(fields) < 9:  # cpu user nice system idle iowait irq softirq steal ...
        return None
    ticks = [int(x) for x in fields[1:9]]  # guest time is already counted in user and nice
    return sum(ticks), ticks[7]


def steal_fraction(start: Sequence[int] | None, end: Sequence[int] | None) -> float | None:
    """The share of CPU time stolen between two `cpu_times` readings, as read or back from JSON (None without
    both, or no time between).

    A wall-clock budget buys fewer steps while other guests take the cores: this says how many fewer."""
    if start is None or end is None or end[0] <= start[0]:
        return None
    return round((end[1] - start[1]) / (end[0] - start[0]), 3)


def mean_steal(records: list[dict]) -> float | None:
    """Wall-time-weighted steal over the records that have it; None when none does."""
    timed = [(r["wall_s"], r["cpu_steal"]) for r in records if r.get("cpu_steal") is not None and r.get("wall_s")]
    total = sum(w for w, _ in timed)
    return round(sum(w * x for w, x in timed) / total, 3) if total else None


def _die_with_parent(sig: int):
    def set_signal() -> None:
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, sig)
        except OSError:
            pass
    return set_signal


class Ledger:
    def __init__(self, path: Path):
        self.path = Path(path)

    def add(self, **record) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def records(self, run: str | None = None, kind: str | None = None) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a kill
                continue
            if (run is None or r.get("run") == run) and (kind is None or r.get("kind") == kind):
                out.append(r)
        return out

    def rename_run(self, old: str, new: str) -> None:
        """Give run `old`'s records the name `new` (a diverged run set aside), rewriting the file atomically."""
        if not self.path.exists():
            return
        lines = []
        for line in self.path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a kill: dropped, as `records` skips it
                continue
            lines.append(json.dumps({**r, "run": new} if r.get("run") == old else r))
        atomic_write_text(self.path, "".join(x + "\n" for x in lines))

    def budget_segments(self, run: str) -> list[dict]:
        """Run `run`'s segments that its wall-clock budget is charged for (calibration and training), in order."""
        return [r for r in self.records(run) if r.get("kind") in TRAINING_KINDS]

    def wall_s(self, run: str) -> float:
        return sum(r["wall_s"] for r in self.budget_segments(run))

    def close_open_segment(self, heartbeat: Path) -> dict | None:
        """A heartbeat left by a killed study: record its time (to the last beat) and remove it.

        Returns the ledger record it added (None: no heartbeat, or one cut before its first beat)."""
        if not heartbeat.exists():
            return None
        try:
            hb = json.loads(heartbeat.read_text())
        except json.JSONDecodeError:
            hb = None
        record = None
        if hb:
            record = {**hb["record"], "wall_s": round(hb["last"] - hb["start"], 1), "interrupted": True,
                      "step": hb.get("step"), "cpu_steal": steal_fraction(hb.get("cpu_start"), hb.get("cpu_last"))}
            self.add(**record)
        heartbeat.unlink()
        return record


def log_segments(log: Path) -> list[str]:
    """The outputs of a run's log segments, oldest first (each starts with a `$ <command>` line that
    `run_logged` writes); [] for a log without one."""
    return ["$ " + part for part in log.read_text().split("\n$ ")[1:]] if log.is_file() else []


def run_logged(cmd: list[str], log: Path, env: dict, ledger: Ledger, record: dict, heartbeat: Path,
               deadline: float | None = None, progress=None, death_signal: int = signal.SIGKILL,
               stop_when=None) -> dict:
    """Run `cmd` (stdin closed, output to `log`), beating `heartbeat`; stop it at `deadline` (epoch s).

    The child gets `death_signal` if the study dies (SIGINT lets `hiervla-demos` finish the episode it is
    writing).
    `progress()` returns the step reached so far (stored with each beat); `stop_when()`, asked after each
    beat, stops the child early when true. Returns the ledger record: `record` + wall_s, returncode,
    stopped_at_deadline, stopped_early, step, cpu_steal (see `steal_fraction`).
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    heartbeat.parent.mkdir(parents=True, exist_ok=True)
    start, cpu_start = time.time(), cpu_times()
    stopped = early = False
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                preexec_fn=_die_with_parent(death_signal))
        while True:
            try:
                proc.wait(timeout=HEARTBEAT_S)
                break
            except subprocess.TimeoutExpired:
                pass
            now = time.time()
            beat = {"record": record, "start": start, "last": now, "pid": proc.pid,
                    "step": progress() if progress else None, "cpu_start": cpu_start, "cpu_last": cpu_times()}
            atomic_write_text(heartbeat, json.dumps(beat))
            early = stop_when is not None and stop_when()
            if early or (deadline is not None and now >= deadline):
                stopped = not early
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                break
    out = {**record, "cmd": shlex.join(cmd), "wall_s": round(time.time() - start, 1), "returncode": proc.returncode,
           "stopped_at_deadline": stopped, "stopped_early": early, "step": progress() if progress else None,
           "cpu_steal": steal_fraction(cpu_start, cpu_times())}
    ledger.add(**out)
    heartbeat.unlink(missing_ok=True)
    return out


def tail(log: Path, n: int = 30) -> str:
    return "\n".join(log.read_text(errors="replace").splitlines()[-n:]) if log.exists() else ""
