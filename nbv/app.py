"""Shared plumbing of the Hydra apps: clean error exits, config access, timers."""

from __future__ import annotations

import contextlib
import functools
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from .configs import conf_dir
from .io import NBVError, no_room
from .runtime import Timer, object_seed  # noqa: F401 (re-exported: the stages' timers and seeds)

CONF_DIR = str(conf_dir())
"""The Hydra config folder (absolute): a checkout's ``conf/``, or the ``nbv/conf`` an installed
wheel ships (:mod:`nbv.configs`)."""

# the config groups' types (nbv/schema.py), which conf/<group>/*.yaml extend: in Hydra's config
# store before anything composes (every entry that composes imports this module for CONF_DIR)
from . import schema as _schema  # noqa: E402

_schema.register()


def _multirun_only(mode, value):
    """``${nbv.multirun_only:${hydra.mode},VALUE}``: VALUE in a job of a multirun (a sweep), else
    null. ``hydra.output_subdir`` (conf/config.yaml) is ``.hydra`` so in a sweep's jobs (each has
    its config snapshot) and null in a single run, which writes into the workflow's folders."""
    return value if getattr(mode, "name", mode) == "MULTIRUN" else None


OmegaConf.register_new_resolver("nbv.multirun_only", _multirun_only, replace=True)


def clean_errors(fn: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """Turn :class:`NBVError` into a one-line message on stderr and exit status 1; so too a write
    that a full disk or a file size limit refused (:func:`nbv.io.no_room`; the atomic writers of
    nbv.io name their file themselves and leave no partial one), naming the file."""

    @functools.wraps(fn)
    def wrapper(cfg: DictConfig):
        watch_driver()
        try:
            return fn(cfg)
        except NBVError as e:
            print(f"nbv error: {e}", file=sys.stderr, flush=True)
            sys.exit(1)
        except Exception as e:
            full = no_room(e)
            if full is None:
                raise
            where = full[1] or f"a file of this job (its output: {OmegaConf.select(cfg, 'io.out')})"
            print(f"nbv error: writing {where}: {full[0]}", file=sys.stderr, flush=True)
            sys.exit(1)

    return wrapper


# ------------------------------------------------------------------------------ Hydra apps

MODE_KEY = re.compile(r"^\s*mode\s*:", re.M)
OTHER_CONFIG_FLAGS = ("--config-dir", "-cd", "--config-path", "-cp", "--config-name", "-cn")


@functools.lru_cache(maxsize=1)
def _conf_sets_a_mode() -> bool:
    """Whether any YAML file under ``conf/`` has a ``mode:`` key (where ``hydra.mode`` could be
    set; any other ``mode:`` key counts too, to err on Hydra's side)."""
    return any(MODE_KEY.search(p.read_text(errors="replace"))
               for p in Path(CONF_DIR).rglob("*.yaml"))


def mode_may_be_set(overrides: list[str], argv: list[str] | None = None) -> bool:
    """Whether ``hydra.mode`` could come from somewhere other than the command line's ``-m``:
    an override that names it (or the search path, or a ``hydra/`` group), another config
    folder or primary config on the command line, or a ``mode:`` key in ``conf/``."""
    argv = sys.argv[1:] if argv is None else argv
    if any("hydra.mode" in o or "hydra.searchpath" in o or o.lstrip("+~").startswith("hydra/")
           for o in overrides):
        return True
    if any(a.split("=", 1)[0] in OTHER_CONFIG_FLAGS for a in argv):
        return True
    return _conf_sets_a_mode()


@contextlib.contextmanager
def _compose_once():
    """Within it, Hydra's run composes the config once instead of twice. Hydra 1.3 first composes
    the whole config only to read ``hydra.mode`` (``Hydra.get_mode``; about half a second of
    every stage job's start), then again for the job. Where nothing but ``-m`` can set the mode
    (:func:`mode_may_be_set`), that first composition is skipped and ``get_mode`` answers None,
    which is what it returns for a config that leaves the mode unset: ``-m`` decides. Anywhere
    else Hydra's own ``get_mode`` runs."""
    try:
        from hydra._internal.hydra import Hydra
    except ImportError:                       # not Hydra 1.3's layout: leave it alone
        yield
        return
    original = getattr(Hydra, "get_mode", None)
    if original is None:
        yield
        return

    def get_mode(self, config_name, overrides):
        if mode_may_be_set(list(overrides)):
            return original(self, config_name, overrides)
        return None

    Hydra.get_mode = get_mode
    try:
        yield
    finally:
        Hydra.get_mode = original


def hydra_app(task: Callable[[DictConfig], Any]) -> Callable[..., Any]:
    """``hydra.main`` of an nbv app (``config.yaml`` of :data:`CONF_DIR`, ``version_base="1.3"``),
    composing the config once per run (:func:`_compose_once`),
    with non-ASCII paths quoted (:func:`quote_non_ascii`)."""
    import hydra

    main = hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")(task)

    @functools.wraps(task)
    def run(*args, **kwargs):
        sys.argv[1:] = quote_non_ascii(sys.argv[1:])
        with _compose_once():
            return main(*args, **kwargs)

    return run


try:  # a Hydra callback (conf/config.yaml: hydra.callbacks)
    from hydra.experimental.callback import Callback as _HydraCallback
except Exception:  # pragma: no cover - hydra is a dependency
    _HydraCallback = object  # type: ignore[assignment,misc]


class SweepFolder(_HydraCallback):  # type: ignore[misc,valid-type]
    """Names a multirun's folder (``hydra.sweep.dir``: ``results/<preset>/multirun/DATE/TIME``)
    on stderr at the start of the sweep and again at its end, with how many of its jobs' folders
    (``<job number>/``, each with its ``.hydra/`` snapshot) are there."""

    def on_multirun_start(self, config, **kwargs) -> None:
        print(f"nbv: sweep folder {config.hydra.sweep.dir}/: one folder per job "
              f"(<job number>/, its config in <job number>/.hydra/)", file=sys.stderr, flush=True)

    def on_multirun_end(self, config, **kwargs) -> None:
        d = Path(str(config.hydra.sweep.dir))
        jobs = [p for p in d.iterdir() if (p / ".hydra").is_dir()] if d.is_dir() else []
        print(f"nbv: sweep done: {len(jobs)} job folder{'s' if len(jobs) != 1 else ''} in {d}/",
              file=sys.stderr, flush=True)


# ------------------------------------------------------------- user strings in Hydra overrides

@functools.lru_cache(maxsize=1)
def _override_parser():
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create()


def _read_back(text: str):
    """What an app reads from the override value ``text``: Hydra's parse, then OmegaConf's
    escapes and interpolations (None: no string, or an error)."""
    try:
        v = _override_parser().parse_override(f"k={text}").value()
        return OmegaConf.create({"k": v}).k if isinstance(v, str) else None
    except Exception:
        return None


@functools.lru_cache(maxsize=4096)
def hydra_str(value: str, quoted: bool = False) -> str:
    """A user's string (a folder, an object name) as the value of a Hydra override ``KEY=VALUE``
    that the app reads back as exactly this text, never as an expression: Hydra's grammar
    (``,`` a sweep, ``[...]`` a list, ``=``, quotes, ``\\``, ``(``) and OmegaConf's interpolation
    (``${...}``, kept as ``\\${``) leave it alone. As it is where Hydra already reads it so (a plain
    path, as the workflow has always passed it; ``quoted``: never), else single-quoted with
    Hydra's escapes. Shell quoting is another step (``nbv.folders.quote``). A string that still
    would not come back as itself is refused, naming it (NBVError)."""
    value = str(value)
    if not quoted and "${" not in value and _read_back(value) == value:
        return value
    from hydra.core.override_parser.types import Quote, QuotedString

    # OmegaConf: `\${` is a literal `${`, and backslashes before it are escapes too
    text = re.sub(r"(\\*)\$\{", lambda m: m.group(1) * 2 + "\\${", value)
    out = QuotedString(text=text, quote=Quote.single).with_quotes()
    if _read_back(out) != value:
        raise NBVError(f"{value!r} cannot be passed to the apps as a Hydra override value (it "
                       "would not read back as itself); rename it")
    return out


def quote_non_ascii(args: list[str]) -> list[str]:
    """Hydra overrides (a command line) with every unquoted value item that holds a non-ASCII
    character quoted (:func:`hydra_str`): Hydra 1.3's lexer refuses any such character outside
    quotes, and the workflow's rules pass paths that hold object names (``io.out=results/
    custom-x/shards/杯子.npz``, lists of them). Only an override that would not parse is
    rewritten, and only into one that parses; the rest stay as they are."""
    out = []
    for a in args:
        key, eq, val = a.partition("=")
        if a.isascii() or not eq or a.startswith("-") or not key.isascii() or "'" in val \
                or '"' in val:
            out.append(a)
            continue
        try:
            _override_parser().parse_override(a)
            out.append(a)
            continue
        except Exception:
            pass
        parts = re.split(r"([\[\],])", val)
        try:
            new = f"{key}=" + "".join(
                p if p.isascii() else p[:len(p) - len(p.lstrip())]
                + hydra_str(p.strip(), quoted=True) + p[len(p.rstrip()):] for p in parts)
            _override_parser().parse_override(new)
        except Exception:
            new = a                              # Hydra names what is wrong with the original
        out.append(new)
    return out


def to_dict(cfg: DictConfig) -> dict:
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def need(cfg: DictConfig, key: str) -> Any:
    """A required option (e.g. ``io.out``), with a clear error naming it."""
    v = OmegaConf.select(cfg, key, default=None)
    if v is None or v == "":
        raise NBVError(f"option {key} is required (pass {key}=...)")
    return v


def model_names() -> tuple[str, ...]:
    """The networks this project defines (:func:`nbv.networks.model_names`: the registry, checked
    against ``conf/model/*.yaml``)."""
    from .networks import model_names as names

    return names()


def use_kernels(cfg: DictConfig) -> bool:
    """Apply the config key ``kernels`` (true | false | null: the environment ``NBV_KERNELS``
    decides, on by default) to :mod:`nbv.kernels`; returns whether they are on."""
    from . import kernels

    v = OmegaConf.select(cfg, "kernels", default=None)
    if v is not None and not isinstance(v, bool):
        raise NBVError(f"kernels={v!r}: expected true, false or null")
    kernels.set_enabled(v)
    return kernels.enabled()


# ----------------------------------------------------------------------------- processes

def process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (clock ticks since boot, from /proc), or None when no
    such process runs: with the pid it names one process even after the pid is reused."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    return stat.rsplit(b")", 1)[1].split()[19].decode()


def process_alive(pid: int, start: str | None = None) -> bool:
    """Whether process ``pid`` runs (and, given ``start``, is the one that started then)."""
    now = process_start(pid)
    return now is not None and (start is None or now == str(start))


def driver_env() -> dict[str, str]:
    """What a workflow exports to its jobs so that they can tell when it is gone."""
    import os
    import socket

    return {"NBV_DRIVER_PID": str(os.getpid()), "NBV_DRIVER_START": process_start(os.getpid()) or "",
            "NBV_DRIVER_HOST": socket.gethostname()}


def watch_driver(interval: float = 1.0) -> bool:
    """In a job started by a workflow on this host (``NBV_DRIVER_*``), a daemon thread that ends
    the job when the Snakemake process that started it is gone (``kill -9`` of Snakemake alone
    would leave it writing into its output folder). Outputs are written atomically and training
    resumes from its last checkpoint, so stopping at any moment loses at most the current epoch.
    Off under SLURM (the driver runs on another node) and outside a workflow; returns whether it
    watches."""
    import os
    import socket
    import threading

    global _WATCHING
    if _WATCHING:
        return True
    pid, start = os.environ.get("NBV_DRIVER_PID"), os.environ.get("NBV_DRIVER_START")
    if not pid or os.environ.get("SLURM_JOB_ID") or \
            os.environ.get("NBV_DRIVER_HOST") != socket.gethostname():
        return False
    if not process_alive(int(pid), start or None):
        print(f"nbv error: the workflow that started this job (pid {pid}) is gone", file=sys.stderr,
              flush=True)
        os._exit(70)

    def loop():
        while True:
            time.sleep(interval)
            if not process_alive(int(pid), start or None):
                print(f"nbv: the workflow that started this job (pid {pid}) is gone: stopping",
                      file=sys.stderr, flush=True)
                os._exit(70)

    threading.Thread(target=loop, name="nbv-watch-driver", daemon=True).start()
    exit_on_interrupt()
    _WATCHING = True
    return True


_WATCHING = False


# ------------------------------------------------------------------- Ctrl-C (SIGINT) of a run
#
# Ctrl-C in a terminal sends SIGINT to the whole foreground process group: Snakemake and every
# job it started (they share its group). `kill -INT` of Snakemake alone reaches Snakemake only:
# its scheduler turns the KeyboardInterrupt into "Terminating processes on user request" and waits
# for the running jobs (the local executor's cancel() shuts its thread pool down, with no signal
# to the jobs), then runs onerror. The workflow's driver therefore passes SIGINT on to its
# processes, as a terminal would (stop_jobs_on_interrupt, from onstart), and each job stops at
# once on the first SIGINT it gets (exit_on_interrupt, from watch_driver).

def descendants(pid: int) -> list[int]:
    """The live processes below ``pid`` (children, theirs, ...; no zombies), from /proc."""
    import os

    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                state, ppid = f.read().rsplit(b")", 1)[1].split()[:2]
        except (OSError, ValueError):
            continue
        if state != b"Z":
            children.setdefault(int(ppid), []).append(int(d))
    out, todo = [], [int(pid)]
    while todo:
        kids = children.get(todo.pop(), [])
        out += kids
        todo += kids
    return out


_INTERRUPTS = 0


def interrupted() -> bool:
    """Whether this workflow driver got SIGINT (:func:`stop_jobs_on_interrupt`)."""
    return _INTERRUPTS > 0


def stop_jobs_on_interrupt(grace: float = 3.0) -> bool:
    """In a workflow's driver (Snakemake's ``onstart``): on SIGINT (Ctrl-C, ``kill -INT``) the
    driver's processes (the jobs' shells, the jobs, their children) get SIGINT too, those still
    alive ``grace`` seconds later SIGKILL, and Snakemake then gets its KeyboardInterrupt as
    before: it waits for the jobs, which are gone by then, and runs ``onerror``. A second SIGINT
    sends SIGKILL at once (and raises nothing: ``onerror`` still closes the MLflow runs); a
    third is Python's plain KeyboardInterrupt. Returns whether the handler is installed: not
    outside the main thread, nor where SIGINT has another handler or is ignored (a driver
    started in the background by a script)."""
    import os
    import signal
    import threading

    me = os.getpid()

    def send(pids, sig) -> None:
        for p in pids:
            try:
                os.kill(p, sig)
            except OSError:
                pass

    def deadline() -> None:
        # jobs the scheduler was starting at the moment of the signal get it too
        seen = set(descendants(me))
        end = time.monotonic() + grace
        while time.monotonic() < end:
            time.sleep(0.1)
            now = set(descendants(me))
            if not now:
                return
            send(now - seen, signal.SIGINT)
            seen |= now
        send(descendants(me), signal.SIGKILL)

    def on_sigint(signum, frame):
        global _INTERRUPTS
        _INTERRUPTS += 1
        if _INTERRUPTS == 1:
            send(descendants(me), signal.SIGINT)
            # not a daemon: a driver that dies of this KeyboardInterrupt still sends the SIGKILL
            threading.Thread(target=deadline, name="nbv-stop-jobs").start()
            # (os.write: print could land inside the main thread's own write to stderr)
            os.write(2, f"nbv: interrupted: the jobs got SIGINT too (SIGKILL in {grace:g} s)\n"
                     .encode())
            raise KeyboardInterrupt
        send(descendants(me), signal.SIGKILL)
        if _INTERRUPTS > 2:
            raise KeyboardInterrupt

    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return False
    try:
        signal.signal(signal.SIGINT, on_sigint)
    except ValueError:          # not the main thread
        return False
    return True


def exit_by_sigint() -> None:
    """End this process now as killed by SIGINT (what a shell expects of a command that
    Ctrl-C stopped), after the ``atexit`` functions and with the std streams flushed, but
    without Python's interpreter teardown (seconds once torch and MLflow are imported)."""
    import atexit
    import os
    import signal

    try:
        atexit._run_exitfuncs()
        for s in (sys.stdout, sys.stderr):
            s.flush()
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
        os._exit(130)


def exit_on_interrupt() -> None:
    """In a workflow's job (and the journal's flush): the first SIGINT raises KeyboardInterrupt
    (the job's MLflow run or journal record ends FAILED as it unwinds), later ones are ignored
    (Ctrl-C in a terminal and the driver passing it on both send one), and the uncaught
    KeyboardInterrupt ends the process at once (:func:`exit_by_sigint`). A handler of the app's
    own, or an ignored SIGINT, is left alone."""
    import signal

    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return

    def on_sigint(signum, frame):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise KeyboardInterrupt

    previous = sys.excepthook

    def hook(kind, value, tb):
        if not issubclass(kind, KeyboardInterrupt):
            return previous(kind, value, tb)
        print("nbv: interrupted (SIGINT): stopping", file=sys.stderr, flush=True)
        exit_by_sigint()

    try:
        signal.signal(signal.SIGINT, on_sigint)
    except ValueError:          # not the main thread
        return
    sys.excepthook = hook
