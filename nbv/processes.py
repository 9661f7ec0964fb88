"""The processes around a workflow run: other Snakemake processes of a working directory (read
from /proc), the locks a killed run left there, and the interpreter the jobs' ``python`` is.
(A job's own driver and interrupt handling: :mod:`nbv.app`.)"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def other_snakemake_here(workdir: Path) -> list[int]:
    """Pids of other Snakemake processes whose working directory is ``workdir`` (this process
    and its ancestors excluded)."""
    mine = {os.getpid()}
    p = os.getpid()
    while p > 1:                                   # ancestors: a wrapper script, a shell
        try:
            with open(f"/proc/{p}/stat", "rb") as f:
                p = int(f.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
        mine.add(p)
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) in mine:
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            if not any(Path(a.decode(errors="replace")).name.startswith("snakemake")
                       for a in argv[:3]):
                continue
            if Path(os.readlink(d / "cwd")).resolve() == workdir:
                found.append(int(d.name))
        except OSError:
            continue
    return found


def clear_stale_locks(workdir: str | Path = ".") -> int:
    """Remove Snakemake's locks of ``workdir`` when no other Snakemake process runs there: they
    are left by a killed run (``kill -9``, a power cut) and would make the same command fail
    with "Directory cannot be locked" until ``snakemake --unlock``. Returns how many it removed."""
    workdir = Path(workdir).resolve()
    locks = workdir / ".snakemake" / "locks"
    files = sorted(locks.glob("*.lock")) if locks.is_dir() else []
    if not files or other_snakemake_here(workdir):
        return 0
    for f in files:
        f.unlink(missing_ok=True)
    print(f"nbv: removed {len(files)} stale Snakemake lock(s) of {workdir} (no other snakemake "
          "runs there: left by a killed run)", file=sys.stderr)
    return len(files)


def use_driver_python() -> None:
    """Put the folder of the interpreter running Snakemake first on PATH, so that a rule's plain
    ``python`` is this one (a `.venv/bin/snakemake` run without an activated venv works); under
    ``--sdm conda`` Snakemake activates the rule's environment in front of it."""
    bindir = os.path.dirname(sys.executable)
    path = os.environ.get("PATH", "")
    if path.split(os.pathsep)[0] != bindir:
        os.environ["PATH"] = bindir + (os.pathsep + path if path else "")
