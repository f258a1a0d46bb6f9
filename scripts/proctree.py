"""A process and its descendants, as the soak (`soak.py`) and the memory budget (`memory.py`)
sample them from /proc."""

import os
import re
from pathlib import Path


def tree(root: int) -> dict:
    """RSS (bytes), open files and CPU ticks of `root` and every live descendant (the stage
    processes run in process groups of their own)."""
    procs, parent = {}, {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()
            parent[int(d)] = int(fields[1])
            rss = 0
            for line in Path(f"/proc/{d}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) * 1024
            procs[int(d)] = {"rss": rss, "fds": None, "ticks": int(fields[11]) + int(fields[12])}
        except (FileNotFoundError, ProcessLookupError, ValueError, PermissionError, IndexError):
            continue
    mine, todo = {}, [root]
    while todo:
        pid = todo.pop()
        if pid not in procs or pid in mine:
            continue
        try:
            procs[pid]["fds"] = len(os.listdir(f"/proc/{pid}/fd"))
        except (FileNotFoundError, PermissionError):
            continue
        mine[pid] = procs[pid]
        todo.extend(c for c, p in parent.items() if p == pid)
    return mine


def breakdown(pid: int, field: str = "Pss") -> dict:
    """A process's memory by cause, kB, from /proc/PID/smaps: proportional set size (a page
    shared by n processes counts 1/n, so the sum over processes counts it once) of the heap and
    anonymous maps (malloc's arenas, thread stacks), each kind of iceoryx2 shared-memory segment
    (`/dev/shm/*.<kind>`: connection queues, data, ...), the executable's own pages and the
    other files (libraries). `field="Rss"`: the resident size by the same causes (a shared page
    counted in every process that maps it)."""
    out = {}
    kind = None
    try:
        exe = os.readlink(f"/proc/{pid}/exe")
        for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
            m = re.match(r"^[0-9a-f]+-[0-9a-f]+ \S+ \S+ \S+ \S+\s*(.*)$", line)
            if m:
                name = m.group(1).strip()
                if name.startswith("/dev/shm/"):
                    kind = "shm " + name.rsplit(".", 1)[-1]
                elif name in ("", "[heap]") or name.startswith("[anon") or name == "[stack]":
                    kind = "heap and anonymous"
                elif name == exe:
                    kind = "executable"
                else:
                    kind = "other files"
            elif line.startswith(field + ":") and kind:
                out[kind] = out.get(kind, 0) + int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return out
