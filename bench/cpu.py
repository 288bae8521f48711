"""CPU time of this process and its descendants, by name, from ``/proc`` (Linux).

``snapshot()`` reads ``utime + stime`` of this process and of every process below it;
each is named by its command (``parkwise tracking ... --shard 1`` is ``tracking-1``, the
bench's own children by their module, a ``multiprocessing`` worker after its parent:
``tracking-1 worker`` for a shard's refit worker). The difference of two snapshots is
the CPU each spent in between (a process started in between counts from its start),
which benches divide by the messages they sent: a cost per message that holds whatever
the machine's load, where a latency does not.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["diff", "process_seconds", "snapshot"]

_TICK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> tuple[int, float] | None:
    """(parent pid, CPU seconds) of a process, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / _TICK


def process_seconds(pid: int) -> float:
    """CPU seconds so far of one process (its threads included); 0 if it is gone."""
    st = _stat(pid)
    return 0.0 if st is None else st[1]


def _args(pid: int) -> list[str] | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    return [a.decode(errors="replace") for a in argv if a]


def _is_worker(args: list[str] | None) -> bool:
    """A ``multiprocessing`` child (``python -c 'from multiprocessing.spawn import ...'``)."""
    if not args or "-c" not in args[:-1]:
        return False
    return "multiprocessing" in args[args.index("-c") + 1]


def _name(pid: int, args: list[str] | None) -> str:
    """``tracking-1`` for ``python -m services.cli tracking ... --shard 1``, ``api_load sink``
    for ``python -m bench.api_load sink ...``; else the program's name (``args``: its
    command line)."""
    if args is None:
        return str(pid)
    if "-m" not in args or args.index("-m") + 1 >= len(args):
        return Path(args[0]).name if args else str(pid)
    i = args.index("-m")
    module, rest = args[i + 1].rsplit(".", 1)[-1], args[i + 2 :]
    if module != "cli":
        return f"{module} {rest[0]}" if rest else module
    name = rest[0] if rest else "parkwise"
    if name == "tracking" and "--shard" in rest[:-1]:
        name += "-" + rest[rest.index("--shard") + 1]
    return name


def snapshot(root: int | None = None) -> dict[str, float]:
    """CPU seconds so far of ``root`` (this process) and every descendant, by name."""
    root = os.getpid() if root is None else root
    stats: dict[int, tuple[int, float]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (st := _stat(int(entry.name))) is not None:
            stats[int(entry.name)] = st
    below = {root}
    grew = True
    while grew:
        grew = False
        for pid, (ppid, _) in stats.items():
            if ppid in below and pid not in below:
                below.add(pid)
                grew = True
    out: dict[str, float] = {}
    for pid in below:
        if pid in stats:
            args = None if pid == root else _args(pid)
            if pid == root:
                name = "bench"
            elif _is_worker(args):
                ppid = stats[pid][0]
                name = ("bench" if ppid == root else _name(ppid, _args(ppid))) + " worker"
            else:
                name = _name(pid, args)
            out[name] = out.get(name, 0.0) + stats[pid][1]
    return out


def diff(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """CPU seconds spent between two snapshots, by name (what started in between counts
    from its start)."""
    return {k: after[k] - before.get(k, 0.0) for k in after}
