"""Damaged shards, found while Snakemake builds the DAG and set aside when a run starts.

A shard (``shards/<object>.npz``) and its sidecar (``shards/<object>.json``, which holds the
shard's SHA-256) are the two outputs of one label job. While the DAG is built, the workflow asks
:func:`shard_damage` of every shard its jobs would read; a damaged pair is reported and its label
job is forced to rerun, so that what depends on it is rebuilt by Snakemake's own rules. Nothing is
written or deleted then: a dry run, ``--summary`` or ``--report`` leaves every file as it was.
When a run starts (``onstart``), :func:`set_aside` moves the damaged pair to
``results/<folder>/damaged/<UTC time>-<what>/``, whose name says what was wrong, instead of letting
Snakemake delete it before the job runs.

What is told apart:

* ``shard-checksum-mismatch``: the sidecar is readable and its ``sha256`` is not the shard's.
* ``sidecar-unreadable``: the sidecar is not the JSON a label job writes (truncated, edited); the
  shard may be intact (its zip CRCs are checked and the message says which), but it cannot be
  verified without its sidecar, so the pair is labelled again.
* ``sidecar-missing``: a shard without a sidecar.
"""

from __future__ import annotations

import json
import os
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

from .io import sha256_file
from .shards import sidecar_path


@dataclass(frozen=True)
class Damage:
    """A damaged shard/sidecar pair: ``kind`` names what is wrong, ``detail`` says it in words."""

    shard: Path
    kind: str
    detail: str

    @property
    def files(self) -> list[Path]:
        return [p for p in (self.shard, sidecar_path(self.shard)) if p.exists()]


def _zip_intact(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return z.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError):
        return False


def shard_damage(shard: str | os.PathLike) -> Damage | None:
    """The damage of an existing shard, or None when it is intact or not written yet (reads only)."""
    shard = Path(shard)
    side = sidecar_path(shard)
    if not shard.is_file():
        return None                      # not labelled yet (or half a pair: Snakemake reruns it)
    if not side.is_file():
        return Damage(shard, "sidecar-missing", f"{side.name} is missing beside {shard.name}")
    try:
        want = json.loads(side.read_text()).get("sha256")
    except (OSError, ValueError, AttributeError):
        want = None
    if not isinstance(want, str):
        state = ("passes its own zip CRCs but cannot be verified without it" if _zip_intact(shard)
                 else "is damaged too (its zip CRCs fail)")
        return Damage(shard, "sidecar-unreadable",
                      f"sidecar {side.name} is unreadable (not the JSON with a sha256 that the label "
                      f"job writes); the shard {shard.name} {state}")
    if sha256_file(shard) != want:
        return Damage(shard, "shard-checksum-mismatch",
                      f"{shard.name} does not match the sha256 in its sidecar {side.name} "
                      "(a damaged shard)")
    return None


class DamageLedger:
    """The damaged shards of one invocation: reported once each while the DAG is built, set aside
    when the run starts (or at once, for a shard first read after the start: a checkpoint's jobs)."""

    def __init__(self) -> None:
        self.found: dict[Path, Damage] = {}
        self.started = False

    def check(self, shard: str | os.PathLike) -> Damage | None:
        shard = Path(shard)
        if shard in self.found:
            return self.found[shard]
        d = shard_damage(shard)
        if d is None:
            return None
        self.found[shard] = d
        print(f"nbv: {d.detail}: its object is labelled again and what reads it rebuilt; the pair is "
              f"moved to {shard.parent.parent / 'damaged'}/ when the run starts (a dry run changes "
              "nothing)", file=sys.stderr)
        if self.started:
            set_aside([d])
        return d

    def start(self) -> list[Path]:
        """``onstart``: move every damaged pair found so far aside; later ones are moved at once."""
        self.started = True
        return set_aside(list(self.found.values()))


def set_aside(damages: list[Damage], stamp: str | None = None) -> list[Path]:
    """Move each damaged pair to ``<folder>/damaged/<stamp>-<kind>/`` (same file names); returns
    the new paths. ``stamp``: UTC ``YYYYmmddTHHMMSSZ`` of now by default."""
    stamp = stamp or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    moved = []
    for d in damages:
        dest = d.shard.parent.parent / "damaged" / f"{stamp}-{d.kind}"
        files = d.files
        if not files:
            continue
        dest.mkdir(parents=True, exist_ok=True)
        for f in files:
            os.replace(f, dest / f.name)
            moved.append(dest / f.name)
        print(f"nbv: moved {', '.join(f.name for f in files)} ({d.kind}) to {dest}/",
              file=sys.stderr)
    return moved
